"""Issue 18 on this machine: the sample sequence (24 frames, 16 cameras) on a local Dask cluster of
1 and of 2 workers (frames per second, the meshes compared), then a run stopped midway twice (a
worker killed, then the whole run killed) and run again.

    PYTHONPATH=native:. python bench/sequence_runs.py OUT.json [--resolution 128] [--device cpu]
"""
import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def _meshes(out: Path) -> dict:
    return {p.name: p.read_bytes() for p in sorted(out.glob("*.ply"))}


def _cli(sequence: Path, out: Path, args, workers: int) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "volrecon", "sequence", str(sequence), "--out", str(out),
                             "--workers", str(workers), "--resolution", str(args.resolution), "--device", args.device],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)


def _wait_for_frames(out: Path, count: int, proc: subprocess.Popen, timeout: float = 600) -> None:
    end = time.time() + timeout
    while len(list(out.glob("*.json"))) < count:
        if proc.poll() is not None or time.time() > end:
            raise RuntimeError(f"the run ended before {count} frames were written: {proc.stderr.read()[-2000:]}")
        time.sleep(0.05)


def _on_dask_cli(sequence: Path, out: Path, args) -> dict:
    from distributed import Client

    scheduler_file = out.parent / "scheduler.json"
    procs = [subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_scheduler", "--scheduler-file",
                               str(scheduler_file), "--host", "127.0.0.1", "--port", "0", "--dashboard-address", ":0"],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
    try:
        while not (scheduler_file.exists() and scheduler_file.stat().st_size):
            time.sleep(0.1)
        address = json.loads(scheduler_file.read_text())["address"]
        procs += [subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_worker", address, "--nthreads", "1",
                                    "--no-dashboard"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
                  for _ in range(2)]
        with Client(address) as client:
            client.wait_for_workers(2, timeout=120)
        subprocess.run([sys.executable, "-m", "volrecon", "sequence", str(sequence), "--out", str(out), "--scheduler",
                        address, "--resolution", str(args.resolution), "--device", args.device, "--quiet"], check=True)
        return _meshes(out)
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            p.wait(timeout=30)


def _frame_by_frame(sequence: Path, out: Path, args) -> dict:
    import volrecon as vr
    from volrecon import mesh

    out.mkdir(parents=True, exist_ok=True)
    for frame in vr.sequence_frames(sequence):
        res = vr.reconstruct(frame.views(), resolution=args.resolution, device=args.device)
        mesh.write_ply(out / f"{frame.id}.ply", res.vertices, res.faces, res.colors)
    return _meshes(out)


def main() -> int:
    import psutil
    import volrecon as vr
    from volrecon.sequence import frame_complete, write_sample_sequence

    p = argparse.ArgumentParser()
    p.add_argument("json")
    p.add_argument("--resolution", type=int, default=128)
    p.add_argument("--device", default="cpu")
    p.add_argument("--frames", type=int, default=24)
    p.add_argument("--views", type=int, default=16)
    args = p.parse_args()
    work = Path(tempfile.mkdtemp(prefix="volrecon-sequence-"))
    sequence = work / "in"
    write_sample_sequence(sequence, frames=args.frames, views=args.views, size=(320, 240), device=args.device)
    record = {"frames": args.frames, "views": args.views, "size": [320, 240], "resolution": args.resolution,
              "device": args.device, "cores": os.cpu_count(), "runs": {}}
    meshes = {}
    for workers in (1, 2):
        out = work / f"out{workers}"
        t0 = time.perf_counter()
        doc = vr.reconstruct_sequence(sequence, out=out, workers=workers, resolution=args.resolution, device=args.device)
        seconds = time.perf_counter() - t0
        meshes[workers] = _meshes(out)
        record["runs"][workers] = {"seconds": seconds, "frames_per_second": args.frames / seconds,
                                   "frame_seconds": [f["seconds"] for f in doc["frames"]],
                                   "done": sum(f["status"] == "done" for f in doc["frames"])}
        print(f"{workers} worker(s): {seconds:.2f} s, {args.frames / seconds:.2f} frames/s", flush=True)
    record["speedup_2_over_1"] = record["runs"][1]["seconds"] / record["runs"][2]["seconds"]
    record["meshes_same_bit_for_bit"] = meshes[1] == meshes[2] and len(meshes[1]) == args.frames

    # A worker killed midway: the scheduler gives its frame to the other, the run ends whole.
    out = work / "killed_worker"
    proc = _cli(sequence, out, args, 2)
    _wait_for_frames(out, args.frames // 3, proc)
    workers = [c for c in psutil.Process(proc.pid).children(recursive=True)
               if "spawn_main" in " ".join(c.cmdline())]  # the workers (not the resource tracker)
    killed = workers[-1].pid if workers else None
    if killed:
        os.kill(killed, signal.SIGKILL)
    _, err = proc.communicate(timeout=900)
    doc = json.loads((out / "sequence.json").read_text())
    record["worker_killed"] = {"killed_pid": killed, "exit": proc.returncode,
                               "statuses": [f["status"] for f in doc["frames"]],
                               "every_frame_once": sorted(f["frame"] for f in doc["frames"]) == sorted(
                                   f"{i:04d}" for i in range(args.frames)),
                               "complete": all(frame_complete(out, f"{i:04d}") for i in range(args.frames)),
                               "meshes_same": _meshes(out) == meshes[2]}

    # The whole run killed midway (a crash, a Ctrl-C that got no say), then run again.
    out = work / "killed_run"
    proc = _cli(sequence, out, args, 2)
    _wait_for_frames(out, args.frames // 2, proc)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    written = sum(frame_complete(out, f"{i:04d}") for i in range(args.frames))
    doc = vr.reconstruct_sequence(sequence, out=out, workers=2, resolution=args.resolution, device=args.device)
    statuses = [f["status"] for f in doc["frames"]]
    record["run_killed"] = {"complete_when_killed": written, "skipped_on_rerun": statuses.count("skipped"),
                            "done_on_rerun": statuses.count("done"),
                            "every_frame_once": [f["frame"] for f in doc["frames"]] == [
                                f"{i:04d}" for i in range(args.frames)],
                            "complete": all(frame_complete(out, f"{i:04d}") for i in range(args.frames)),
                            "leftover_parts": len(list(out.glob("*.part"))),
                            "meshes_same": _meshes(out) == meshes[2]}
    # The same sequence on `dask scheduler` and two `dask worker` processes started by hand, and
    # frame by frame with reconstruct() in this process: the same bytes.
    record["dask_cli"] = _on_dask_cli(sequence, work / "dask_cli", args) == meshes[2]
    record["frame_by_frame_same"] = _frame_by_frame(sequence, work / "direct", args) == meshes[2]
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(record, indent=1))
    print(json.dumps({k: v for k, v in record.items() if k != "runs"}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
