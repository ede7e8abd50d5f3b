"""Where the host's time goes inside one whole reconstruct (issue 17) and one sequence frame (issue
18), after a warm-up: `python3 bench/host_profile.py [--device D] method:scene:resolution:views:WxH ...
[sequence:resolution:views:WxH]`. On a GPU the kernels run asynchronously: their time shows where the
host waits for them (a copy back, a synchronize)."""
import argparse
import cProfile
import io
import pstats
import tempfile
import time
from pathlib import Path

import volrecon as vr
from volrecon.synthetic import make_scene


def profiled(call, top: int) -> None:
    profile = cProfile.Profile()
    t0 = time.perf_counter()
    profile.enable()
    call()
    profile.disable()
    print(f"  wall {time.perf_counter() - t0:.3f} s")
    for order in ("cumulative", "tottime"):
        text = io.StringIO()
        pstats.Stats(profile, stream=text).sort_stats(order).print_stats(top)
        body = text.getvalue().splitlines()
        start = next(i for i, line in enumerate(body) if line.lstrip().startswith("ncalls"))
        print(f"  by {order}:")
        print("\n".join("    " + line[:150] for line in body[start:start + top + 1]))


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("specs", nargs="+")
    p.add_argument("--device", default="cuda:0")
    p.add_argument("--top", type=int, default=30)
    args = p.parse_args()
    for spec in args.specs:
        parts = spec.split(":")
        if parts[0] == "sequence":
            from volrecon.sequence import frame_complete, run_frame, sequence_frames, write_sample_sequence

            res, views, size = int(parts[1]), int(parts[2]), tuple(int(x) for x in parts[3].split("x"))
            work = Path(tempfile.mkdtemp(prefix="volrecon-profile-"))
            write_sample_sequence(work / "in", frames=3, views=views, size=size, device=args.device)
            frames = sequence_frames(work / "in")
            (work / "out").mkdir()
            run_frame(frames[0], str(work / "out"), "visual_hull", res, args.device, {}, None)
            print(f"{spec}: one frame (its own process would have loaded the kernels with its first)")
            profiled(lambda: run_frame(frames[1], str(work / "out"), "visual_hull", res, args.device, {}, None),
                     args.top)
            continue
        method, scene, res, views, size = parts
        w, h = (int(x) for x in size.split("x"))
        vs = make_scene(scene, views=int(views), size=(w, h), device=args.device)
        vs.ground_truth = None  # the bench's comparison with the true shape is no part of the user's wait
        # Two warm-ups at the size profiled: a CUDA graph's capture loads every Warp module imported
        # so far. After one warm-up, an H100 profile of convex compiled 4 modules (8 s) at its first
        # capture, on a cold kernel cache: modules imported late in the warm-up (the first mesh
        # imports warp.geometry's).
        for _ in range(2):
            vr.reconstruct(vs, method=method, resolution=int(res), device=args.device)
        vs._cache.clear()
        print(f"{spec}:")
        run = {}
        profiled(lambda: run.update(r=vr.reconstruct(vs, method=method, resolution=int(res), device=args.device)),
                 args.top)
        print("  stages", {k: round(v, 3) for k, v in run["r"].report["seconds"].items()})


if __name__ == "__main__":
    main()
