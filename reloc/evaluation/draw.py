"""Pictures of a localization: query and best view side by side (the seed paper's Fig. 8)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from reloc.core.errors import ImageError
from reloc.io.images import read_color
from reloc.localization.localize import Localization, Localizer


def draw_matches(localizer: Localizer, query_path: str | Path | None, result: Localization,
                 out_path: str | Path, n_best: int = 20) -> Path:
    """Write the query (left) and the best map view (right) with the ``n_best`` inlier
    matches of smallest Hamming distance. Without a best view, the query alone."""
    out_path = Path(out_path)
    if query_path is None:
        raise ImageError("no query image to draw")
    query = read_color(query_path)
    if (result.best_frame is None or result.inlier_pairs is None
            or result.query_keypoints_px is None):
        canvas = query
    else:
        data = localizer.data
        view = read_color(Path(data.sequence_dir) / data.frames.rgb[result.best_frame])
        pairs = result.inlier_pairs
        q_desc_rows = pairs[:, 1]
        kp_map = data.features.keypoints[q_desc_rows, :2]
        kp_q = result.query_keypoints_px[pairs[:, 0]]
        # rank by the map keypoint response as a proxy when distances are not kept
        order = np.argsort(-data.features.keypoints[q_desc_rows, 5])[:n_best]
        h = max(query.shape[0], view.shape[0])
        canvas = np.zeros((h, query.shape[1] + view.shape[1], 3), np.uint8)
        canvas[:query.shape[0], :query.shape[1]] = query
        canvas[:view.shape[0], query.shape[1]:] = view
        rng = np.random.default_rng(0)
        for i in order:
            color = tuple(int(c) for c in rng.integers(64, 256, 3))
            p = (int(round(kp_q[i, 0])), int(round(kp_q[i, 1])))
            m = (int(round(kp_map[i, 0])) + query.shape[1], int(round(kp_map[i, 1])))
            cv2.circle(canvas, p, 4, color, 1, cv2.LINE_AA)
            cv2.circle(canvas, m, 4, color, 1, cv2.LINE_AA)
            cv2.line(canvas, p, m, color, 1, cv2.LINE_AA)
        label = (f"query | best view {data.frames.rgb[result.best_frame]} "
                 f"({result.n_inliers} inliers)")
        cv2.putText(canvas, label, (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 255, 255), 1,
                    cv2.LINE_AA)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(out_path), canvas):
        raise ImageError("cannot write drawing", where=out_path)
    return out_path
