"""Is a track's error the likelihood's or the search's?

For every n-th tracked frame, fit the model's pose nearest the truth's 22
keypoints (3D least squares from the estimate) and compare the chamfer of
that pose with the estimate's.  Where the truth-nearest pose scores better,
the filter did not find what its likelihood prefers (a search failure);
where it scores worse, the likelihood itself prefers the wrong pose (a model
or silhouette bias).  With ``--wrist-cut CM`` the estimate is scored on the
silhouettes cut at the previous estimate's wrist, as the tracker scored it,
and the truth-nearest pose on the silhouettes cut at its own wrist (and,
with ``--same-cut``, on the estimate's cut too).

    python deploy/analysis/truth_nearest.py TRACKS SEQ --hand hand.toml --wrist-cut 1.5 --every 7
"""
from __future__ import annotations

import argparse
import json

import numpy as np
from scipy.optimize import least_squares

from common.camera import load_calibration
from common.hand import HandShape, forward_kinematics
from common.render import ChamferSettings
from common.sequence import Sequence
from common.tracks import load_tracks
from common.wrist import cut_beyond_wrist
from worker.evaluators import LocalEvaluator


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("tracks")
    ap.add_argument("seq")
    ap.add_argument("--hand", required=True, help="the hand file the track used")
    ap.add_argument("--wrist-cut", type=float, default=None, help="the track's --wrist-cut")
    ap.add_argument("--same-cut", action="store_true", help="also score the truth-nearest pose on the estimate's cut")
    ap.add_argument("--every", type=int, default=5, help="every n-th tracked frame")
    ap.add_argument("--json", default=None, help="write the rows here")
    a = ap.parse_args()
    seq = Sequence.open(a.seq)
    cams = load_calibration(seq.calibration_path)
    shape = HandShape.load(a.hand)
    tr, truth, labels = load_tracks(a.tracks), seq.truth(), seq.labels()
    at = {int(f): i for i, f in enumerate(truth.frames)}
    ev = LocalEvaluator(shape, cams, ChamferSettings(), device="cpu")

    def cut(raw, pose):
        return raw if a.wrist_cut is None else cut_beyond_wrist(raw, pose, shape, cams, a.wrist_cut)

    def score(sils, pose):
        ev.set_frame(0, sils)
        return float(ev.evaluate(pose[None].astype(np.float32)).sum())

    rows = []
    for j in range(0, len(tr.frames), a.every):
        f, est = int(tr.frames[j]), tr.poses[j]
        kp = truth.keypoints3d[at[f]]
        near = least_squares(lambda p: (forward_kinematics(p, shape).keypoints[0] - kp).ravel(), est,
                             x_scale=np.r_[np.full(24, 10.0), np.ones(3)]).x
        raw = seq.read_silhouettes(f)
        est_cut = cut(raw, tr.poses[j - 1] if j else est)
        row = {"frame": f, "label": labels.get(f, ""),
               "estimate_error": float(np.linalg.norm(tr.keypoints3d[j] - kp, axis=1).mean()),
               "nearest_error": float(np.linalg.norm(forward_kinematics(near, shape).keypoints[0] - kp,
                                                     axis=1).mean()),
               "estimate_chamfer": score(est_cut, est), "nearest_chamfer": score(cut(raw, near), near)}
        if a.same_cut:
            row["nearest_chamfer_on_estimate_cut"] = score(est_cut, near)
        rows.append(row)
        print(" ".join(f"{k} {v:.2f}" if isinstance(v, float) else f"{k} {v}" for k, v in row.items()), flush=True)
    better = np.mean([r["nearest_chamfer"] < r["estimate_chamfer"] for r in rows])
    print(f"{len(rows)} frames: the truth-nearest pose scores better in {better:.0%}; mean keypoint error "
          f"{np.mean([r['estimate_error'] for r in rows]):.2f} (estimate), "
          f"{np.mean([r['nearest_error'] for r in rows]):.2f} (truth-nearest)")
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(rows, fh, indent=1)


if __name__ == "__main__":
    main()
