"""Warp's GPU timing results (wp.timing_end()) grouped by kernel or copy, for the kernel-time scripts."""
import collections


def by_activity(results, *, width: int = 60) -> list[tuple[str, int, float]]:
    """(name, count, milliseconds) per kernel or copy, the costliest first; a kernel's name is cut
    before Warp's "_cuda_kernel" suffix and to ``width`` characters."""
    grouped = collections.defaultdict(lambda: [0, 0.0])
    for r in results:
        entry = grouped[r.name.split("_cuda_kernel")[0][:width]]
        entry[0] += 1
        entry[1] += r.elapsed
    return sorted(((name, n, ms) for name, (n, ms) in grouped.items()), key=lambda row: -row[2])
