"""Quality of labels against ground truth (simulator gt/; never used by the pipeline itself).

Per class precision / recall / IoU over the four classes 1-4 on the points the annotation decided
(uncertain predictions are reported as a share, and `strict_*` figures count them as wrong);
dynamic-vs-static SA, DA, AA, HA as in the KTH DynamicMap benchmark (uncertain counts as static there);
ATE of estimated poses after one rigid alignment of all sessions together.
"""

from __future__ import annotations

import numpy as np

from sogm.core.classes import LABEL_NAMES, Label

CLASSES = (Label.GROUND, Label.PERMANENT, Label.MOVABLE, Label.DYNAMIC)


class Confusion:
    """Accumulates a 5 x 5 confusion matrix: rows gt label, columns predicted label."""

    def __init__(self):
        self.m = np.zeros((len(Label), len(Label)), np.int64)

    def add(self, gt: np.ndarray, pred: np.ndarray) -> None:
        gt, pred = np.asarray(gt, np.int64), np.asarray(pred, np.int64)
        if gt.shape != pred.shape:
            raise ValueError(f"gt {gt.shape} and predicted {pred.shape} labels differ in shape")
        self.m += np.bincount(gt * len(Label) + pred, minlength=len(Label) ** 2).reshape(len(Label), len(Label))

    def __iadd__(self, other: "Confusion") -> "Confusion":
        self.m += other.m
        return self

    def summary(self) -> dict:
        m = self.m.astype(np.float64)
        n = m.sum()
        decided = m[:, 1:]  # predictions other than uncertain
        out = {"points": int(n), "uncertain_share": float(m[:, 0].sum() / max(n, 1))}
        ious, strict = [], []
        for c in CLASSES:
            tp = m[c, c]
            fp = decided[:, c - 1].sum() - tp
            fn_decided = m[c, 1:].sum() - tp  # gt c predicted as another class
            fn_all = m[c].sum() - tp  # ... or uncertain
            iou = tp / max(tp + fp + fn_decided, 1)
            siou = tp / max(tp + fp + fn_all, 1)
            ious.append(iou)
            strict.append(siou)
            out[LABEL_NAMES[c]] = {"precision": float(tp / max(tp + fp, 1)),
                                   "recall": float(tp / max(tp + fn_decided, 1)),
                                   "iou": float(iou), "strict_iou": float(siou),
                                   "uncertain_share": float(m[c, 0] / max(m[c].sum(), 1)), "gt_points": int(m[c].sum())}
        out["miou"] = float(np.mean(ious))
        out["strict_miou"] = float(np.mean(strict))
        out.update(dynamic_scores(self.m))
        return out


def dynamic_scores(m: np.ndarray) -> dict:
    """SA, DA, AA, HA (in %) from a confusion matrix: dynamic = label 4, everything else static."""
    d = int(Label.DYNAMIC)
    gt_dyn, pred_dyn = m[d].sum(), m[:, d].sum()
    gt_sta = m.sum() - gt_dyn
    tp_dyn = m[d, d]
    tp_sta = gt_sta - (pred_dyn - tp_dyn)
    return sa_da(tp_sta, gt_sta, tp_dyn, gt_dyn)


def sa_da(tp_static, gt_static, tp_dynamic, gt_dynamic) -> dict:
    sa = 100.0 * tp_static / max(gt_static, 1)
    da = 100.0 * tp_dynamic / max(gt_dynamic, 1)
    aa = float(np.sqrt(sa * da))
    ha = float(2 * sa * da / max(sa + da, 1e-9))
    return {"SA": float(sa), "DA": float(da), "AA": aa, "HA": ha}


def binary_confusion(gt_dynamic: np.ndarray, pred_dynamic: np.ndarray) -> np.ndarray:
    """(4,) counts [tp_static, gt_static, tp_dynamic, gt_dynamic] for boolean arrays."""
    g, p = np.asarray(gt_dynamic, bool), np.asarray(pred_dynamic, bool)
    return np.array([np.sum(~g & ~p), np.sum(~g), np.sum(g & p), np.sum(g)], np.int64)


def rigid_align(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """4 x 4 rigid transform T minimising |T src - dst| (Kabsch/Umeyama, no scale); (N, 3) inputs."""
    ms, md = src.mean(0), dst.mean(0)
    u, _, vt = np.linalg.svd((dst - md).T @ (src - ms))
    s = np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))])
    T = np.eye(4)
    T[:3, :3] = u @ s @ vt
    T[:3, 3] = md - T[:3, :3] @ ms
    return T


def ate(estimated: list[np.ndarray], truth: list[np.ndarray]) -> dict:
    """Absolute trajectory error (m) of several sessions' (N_i, 4, 4) poses, one rigid alignment for all
    (so errors in aligning sessions to each other count), and per session."""
    est = np.vstack([e[:, :3, 3] for e in estimated])
    gt = np.vstack([g[:, :3, 3] for g in truth])
    T = rigid_align(est, gt)
    err = np.linalg.norm(est @ T[:3, :3].T + T[:3, 3] - gt, axis=1)
    splits = np.cumsum([len(e) for e in estimated])[:-1]
    return {"ate_rmse": float(np.sqrt(np.mean(err ** 2))), "ate_max": float(err.max()),
            "ate_rmse_per_session": [float(np.sqrt(np.mean(e ** 2))) for e in np.split(err, splits)]}
