"""Issue 18 on the GPU machine: frames per second of the sample sequence (24 frames, 16 cameras of
640x480) for the hull at 256^3 on one GPU worker of a local Dask cluster.

    PYTHONPATH=native:. python3 bench/sequence_gpu.py OUT.json [--resolution 256] [--device cuda:0]
"""
import argparse
import json
import sys
import tempfile
import time
from pathlib import Path


def main() -> int:
    import volrecon as vr
    from volrecon.sequence import write_sample_sequence

    p = argparse.ArgumentParser()
    p.add_argument("json")
    p.add_argument("--resolution", type=int, default=256)
    p.add_argument("--device", default="cuda:0")
    p.add_argument("--frames", type=int, default=24)
    p.add_argument("--views", type=int, default=16)
    p.add_argument("--size", default="640x480")
    args = p.parse_args()
    size = tuple(int(x) for x in args.size.split("x"))
    work = Path(tempfile.mkdtemp(prefix="volrecon-sequence-"))
    write_sample_sequence(work / "in", frames=args.frames, views=args.views, size=size, device=args.device)
    from distributed import Client, LocalCluster

    record = {"frames": args.frames, "views": args.views, "size": list(size), "resolution": args.resolution,
              "device": args.device, "workers": 1}
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=None) as cluster, \
            Client(cluster) as client:
        # The worker's first frame compiles or loads the kernels: a warm-up sequence of its own.
        vr.reconstruct_sequence(work / "in", out=work / "warm", client=client, resolution=args.resolution,
                                device=args.device)
        t0 = time.perf_counter()
        doc = vr.reconstruct_sequence(work / "in", out=work / "out", client=client, resolution=args.resolution,
                                      device=args.device)
        seconds = time.perf_counter() - t0
    frame_seconds = [f["seconds"] for f in doc["frames"]]
    record.update(seconds=seconds, frames_per_second=args.frames / seconds, frame_seconds=frame_seconds,
                  frames_per_second_in_tasks=args.frames / sum(frame_seconds),
                  done=sum(f["status"] == "done" for f in doc["frames"]))
    Path(args.json).write_text(json.dumps(record, indent=1))
    print(json.dumps({k: v for k, v in record.items() if k != "frame_seconds"}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
