"""A run that measures its own input: when the result disagrees with some view's mask, say which
cameras, what looks wrong with them and what to do.

The checks, on the views the result drew worst (silhouette IoU below :data:`SUSPECT_IOU`):

- the box cuts the object off: much of the view's mask lies outside the box's outline;
- two views have each other's photos: what the other views agree on, drawn into each of the two,
  matches the other's mask better than its own;
- the view disagrees with all the others: what they agree on, drawn into it, misses its mask.

"What the others agree on" is a coarse visual hull on a lattice of the box, from every view but
the suspects, drawn into the suspect's image at a coarse scale.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .viewset import BACKGROUND, OBJECT, ViewSet

SUSPECT_IOU = 0.9
LATTICE = 40  # lattice points per box axis for the consensus hull
DRAWN_PIXELS = 96  # longest side of the coarse images the consensus is compared in
MOSTLY_OUTSIDE = 0.25  # share of a mask outside the box's outline that means the box cuts it
MAX_NAMED = 4
ODD_FIT = 0.1  # a view whose fit to the consensus is this far below the typical view's is odd


@dataclass
class Suspect:
    camera: str
    silhouette_iou: float
    problem: str  # "mask_outside_box", "swapped", "disagrees", "poor_fit"
    advice: str

    def as_dict(self) -> dict:
        return {"camera": self.camera, "silhouette_iou": round(self.silhouette_iou, 4), "problem": self.problem,
                "advice": self.advice}


def _box_outline(views: ViewSet, v: int) -> np.ndarray | None:
    """The pixels inside the box's projected outline in view ``v`` (None: the box reaches behind
    the camera, so its outline is unbounded)."""
    from scipy.spatial import ConvexHull
    from skimage.draw import polygon

    corners = views.box_corners()
    q = np.concatenate([corners, np.ones((8, 1))], axis=1) @ views.projection_matrices()[v].T
    if np.any(q[:, 2] <= 1e-9):
        return None
    uv = q[:, :2] / q[:, 2:3]
    h, w = views.masks[v].shape
    hull = uv[ConvexHull(uv).vertices]
    inside = np.zeros((h, w), bool)
    rr, cc = polygon(hull[:, 1] - 0.5, hull[:, 0] - 0.5, shape=(h, w))
    inside[rr, cc] = True
    return inside


def _outside_share(views: ViewSet, v: int) -> float:
    obj = views.masks[v] == OBJECT
    if not obj.any():
        return 0.0
    outline = _box_outline(views, v)
    return 0.0 if outline is None else float(np.count_nonzero(obj & ~outline) / np.count_nonzero(obj))


def _lattice(views: ViewSet) -> np.ndarray:
    axis = (np.arange(LATTICE) + 0.5) / LATTICE * 2.0 - 1.0
    unit = np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), axis=-1).reshape(-1, 3)
    return unit @ views.box_to_world[:3, :3].T + views.box_to_world[:3, 3]


def _projections(views: ViewSet, points: np.ndarray):
    """Per view: coarse pixel (row, col) of each point, whether it lands in the image in front,
    and whether that pixel is not background."""
    hom = np.concatenate([points, np.ones((len(points), 1))], axis=1)
    out = []
    for v, P in enumerate(views.projection_matrices()):
        q = hom @ P.T
        front = q[:, 2] > 1e-9
        z = np.where(front, q[:, 2], 1.0)
        u, y = q[:, 0] / z, q[:, 1] / z
        h, w = views.masks[v].shape
        seen = front & (u >= 0) & (y >= 0) & (u < w) & (y < h)
        ui, yi = np.where(seen, u, 0).astype(np.int64), np.where(seen, y, 0).astype(np.int64)
        in_mask = ~seen | (views.masks[v][yi, ui] != BACKGROUND)  # outside the image: unconstrained
        scale = max(h, w) / DRAWN_PIXELS
        out.append((np.minimum((yi / scale).astype(np.int64), int(h / scale)),
                    np.minimum((ui / scale).astype(np.int64), int(w / scale)), seen, in_mask, scale))
    return out


def _coarse_mask(views: ViewSet, v: int, scale: float) -> np.ndarray:
    h, w = views.masks[v].shape
    rows = np.minimum((np.arange(h) / scale).astype(np.int64), int(h / scale))
    cols = np.minimum((np.arange(w) / scale).astype(np.int64), int(w / scale))
    out = np.zeros((int(h / scale) + 1, int(w / scale) + 1), bool)
    obj = views.masks[v] == OBJECT
    r, c = np.nonzero(obj)
    out[rows[r], cols[c]] = True
    return out


def _drawn(rows, cols, seen, keep, shape) -> np.ndarray:
    from scipy.ndimage import binary_closing

    out = np.zeros(shape, bool)
    sel = keep & seen
    out[rows[sel], cols[sel]] = True
    return binary_closing(out, iterations=1) | out


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    union = np.count_nonzero(a | b)
    return float(np.count_nonzero(a & b) / union) if union else 1.0


def _consensus_fits(views: ViewSet, proj, inside: np.ndarray, tolerated: int) -> tuple[np.ndarray, dict]:
    """Per view, the IoU of its coarse mask with what the other views agree on (every lattice
    point inside all but ``tolerated`` of the others' silhouettes), drawn into it; and the
    coarse masks."""
    count = inside.sum(axis=0)
    fits, masks = np.ones(len(views)), {}
    for v in range(len(views)):
        rows, cols, seen, _, scale = proj[v]
        masks[v] = _coarse_mask(views, v, scale)
        agreed = (count - inside[v]) >= len(views) - 1 - tolerated
        fits[v] = _iou(_drawn(rows, cols, seen, agreed, masks[v].shape), masks[v])
    return fits, masks


def suspect_views(views: ViewSet, silhouette_ious) -> list[Suspect]:
    """When some camera's silhouette IoU is below :data:`SUSPECT_IOU`: the cameras to blame, worst
    first (at most :data:`MAX_NAMED`), each with what looks wrong and what to do."""
    ious = np.asarray(silhouette_ious, np.float64)
    if not np.any(ious < SUSPECT_IOU):
        return []
    names = [str(n) for n in views.names]
    worst = [int(v) for v in np.argsort(ious, kind="stable") if ious[v] < SUSPECT_IOU]
    out: dict[int, Suspect] = {}
    shares = {v: _outside_share(views, v) for v in worst}
    for v in worst:
        if shares[v] >= MOSTLY_OUTSIDE:
            out[v] = Suspect(names[v], float(ious[v]), "mask_outside_box",
                             f"{100 * shares[v]:.0f}% of its mask lies outside the reconstruction box")
    if not out and len(views) >= 4:
        proj = _projections(views, _lattice(views))
        inside = np.array([p[3] for p in proj])
        # Two wrong views are outvoted, so a view is judged by the others even when it is one of them.
        tolerated = min(2, len(views) - 3)
        fits, masks = _consensus_fits(views, proj, inside, tolerated)
        typical = float(np.median(fits))
        odd = [int(v) for v in np.argsort(fits, kind="stable") if fits[v] < typical - ODD_FIT]
        for i, a in enumerate(odd):
            for b in odd[i + 1:]:
                if a in out or b in out or masks[a].shape != masks[b].shape:
                    continue
                count = inside.sum(axis=0) - inside[a] - inside[b]
                agreed = count >= len(views) - 2 - tolerated
                ab = _iou(_drawn(*proj[a][:3], agreed, masks[a].shape), masks[b])
                ba = _iou(_drawn(*proj[b][:3], agreed, masks[b].shape), masks[a])
                if min(ab, ba) > max(fits[a], fits[b]) + 0.15:
                    for v, other in ((a, b), (b, a)):
                        out[v] = Suspect(names[v], float(ious[v]), "swapped",
                                         f"its photo and mask look like those of camera {names[other]!r} (swap them)")
        for v in odd:
            if v not in out:
                out[v] = Suspect(names[v], float(ious[v]), "disagrees",
                                 f"its mask disagrees with what all the other views agree on (IoU {fits[v]:.2f}): check "
                                 "its mask, its photo and its camera's pose")
    if not out:
        for v in worst[:MAX_NAMED]:
            out[v] = Suspect(names[v], float(ious[v]), "poor_fit",
                             "the result matches its mask poorly: check its mask (threshold, key colour) and that the "
                             "box holds the whole object")
    ranked = sorted(out, key=lambda v: (ious[v], v))
    return [out[v] for v in ranked[:MAX_NAMED]]


def why_empty(views: ViewSet) -> str | None:
    """When the box cuts the object off in some views, that in words (the cameras, worst first),
    else None."""
    shares = [(_outside_share(views, v), v) for v in range(len(views))]
    cut = sorted(((s, v) for s, v in shares if s >= MOSTLY_OUTSIDE), reverse=True)
    if len(cut) < max(2, len(views) // 4):
        return None  # one view's mask off the box is that view's fault, not the box's
    named = ", ".join(f"{str(views.names[v])!r} ({100 * s:.0f}%)" for s, v in cut[:MAX_NAMED])
    return (f"the box cuts the object off: in {len(cut)} of {len(views)} views most of the mask lies outside the "
            f"reconstruction box ({named}); {ADVICE['mask_outside_box']}")


ADVICE = {
    "mask_outside_box": "the box cuts the object off in these views: grow the box around the object, or press "
                        "Auto Box (vr.auto_box)",
    "swapped": "two views have each other's photos: swap them back",
    "disagrees": "check these views' masks, photos and camera poses, or leave them out",
    "poor_fit": "check the masks (threshold, key colour) and that the box holds the whole object",
}


def warning_of(suspects: list[Suspect]) -> str:
    """One line for the user: the worst cameras, what is wrong with each and what to do."""
    worst = "; ".join(f"camera {s.camera!r} (IoU {s.silhouette_iou:.2f}): {s.advice}" for s in suspects)
    todo = "; ".join(dict.fromkeys(ADVICE[s.problem] for s in suspects))
    return f"the result disagrees with some views (silhouette IoU below {SUSPECT_IOU}): {worst}. What to do: {todo}"
