"""Gross encoder errors, found before the joint fit trusts any reading.

One corrupted reading (1000 instead of 2.9e8) has enough leverage on the encoder scale to
drag a least-squares start, and a Huber fit after it, anywhere: the robust loss bounds an
observation's residual weight, not its leverage. So the start does not trust every reading:

1. the belt's velocity per count ``v`` (robot frame, mm/count) is the component-wise
   **median** of ``(p_j − p_i) / (c_j − c_i)`` over pairs of touches of the same target;
2. every pair of observations of a target is tested against it: two touches agree when
   ``p_j − p_i ≈ v (c_j − c_i)``; a sighting and a touch agree when the touch, carried by the
   belt to the sighting's reading, projects onto the sighting under a camera pose fitted by
   RANSAC (``solvePnPRansac`` for pixels, a RANSAC rigid fit for camera points), both within
   :data:`PAIR_TOLERANCE_MM`;
3. an observation that agrees with no other observation of its target while disagreeing
   with at least one is flagged. When a target has only two observations and they disagree,
   the one whose reading lies far outside the session's readings is the suspect; if neither
   does, both are flagged (one of them is wrong, the data cannot say which).

Errors smaller than the tolerance have little leverage; the fit's per-observation χ² test
catches them like a mis-placed touch. Units: mm, counts, px.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field, replace

import numpy as np

from calib.session import Session, Sightings, Touches
from kinematics.belt import encoder_delta

log = logging.getLogger(__name__)

PAIR_TOLERANCE_MM = 30.0     # a pair disagreeing by more is not explained by noise or the robot
OUTSIDE_SPREAD = 20.0        # a reading this many robust spreads from the session's median
RANSAC_SEED = 0


@dataclass
class EncoderScreen:
    """Observations (session indices) whose encoder reading disagrees with their target's."""

    flagged: list = field(default_factory=list)
    reasons: dict = field(default_factory=dict)      # observation index → words
    velocity_mm_per_count: np.ndarray | None = None
    note: str = ""


def _relative_readings(session: Session, readings) -> np.ndarray:
    """Readings as counts from the session's median reading, float. Differences are taken
    wrap-aware from one actual reading first (a median of raw readings on both sides of a
    wrap would lie half a counter away from all of them)."""
    readings = np.asarray(readings, dtype=np.int64)
    rel = encoder_delta(readings, int(readings[0]), session.encoder_bits,
                        session.encoder_signed).astype(float)
    return rel - np.median(rel)


def _pairs_within(groups_a, groups_b, same: bool):
    """Index pairs (i, j) with groups_a[i] == groups_b[j] (and i < j when ``same``),
    vectorised: members of a group are adjacent once sorted."""
    order = np.argsort(groups_b, kind="stable")
    sorted_b = groups_b[order]
    start = np.searchsorted(sorted_b, groups_a, side="left")
    count = np.searchsorted(sorted_b, groups_a, side="right") - start
    i = np.repeat(np.arange(len(groups_a)), count)
    offset = np.arange(len(i)) - np.repeat(np.cumsum(count) - count, count)
    j = order[np.repeat(start, count) + offset]
    keep = i < j if same else np.ones(len(i), bool)
    return i[keep], j[keep]


def _kabsch(src, dst):
    """(R, t) minimising |R src + t − dst|² (points (N,3)): calib.paper's rigid fit."""
    from calib.paper import _kabsch as rigid_fit
    H = rigid_fit(src, dst)
    return H[:3, :3], H[:3, 3]


def _rigid_ransac(cam, robot, tol, rng, rounds=200):
    """Robot → camera rigid transform from 3-point samples; the largest consensus refitted."""
    best = np.zeros(len(cam), bool)
    for _ in range(rounds if len(cam) > 3 else 1):
        pick = rng.choice(len(cam), 3, replace=False)
        R, t = _kabsch(robot[pick], cam[pick])
        inl = np.linalg.norm(robot @ R.T + t - cam, axis=1) < tol
        if inl.sum() > best.sum():
            best = inl
    if best.sum() < 3:
        return None
    return _kabsch(robot[best], cam[best])


def _camera_errors_mm(session: Session, s_idx, robot_pts, rng):
    """Per (sighting, touch) pair: how far (mm, at the point's depth) the touch carried to
    the sighting's reading is from the sighting, under a RANSAC camera pose; None if no pose."""
    sg = session.sightings
    px = sg.is_pixel[s_idx]
    err = np.full(len(s_idx), np.nan)
    if np.any(~px) and np.sum(~px) >= 3:
        cam = sg.camera_xyz[s_idx[~px]]
        pose = _rigid_ransac(cam, robot_pts[~px], PAIR_TOLERANCE_MM, rng)
        if pose is not None:
            R, t = pose
            err[~px] = np.linalg.norm(robot_pts[~px] @ R.T + t - cam, axis=1)
    if np.any(px) and np.sum(px) >= 6 and session.camera is not None:
        import cv2
        K, dist = session.camera.K, session.camera.dist
        obj = np.ascontiguousarray(robot_pts[px], dtype=float)
        img = np.ascontiguousarray(sg.pixel[s_idx[px]], dtype=float)
        tol_px = K[0, 0] * PAIR_TOLERANCE_MM / 1000.0      # at about 1 m: refined below
        cv2.setRNGSeed(RANSAC_SEED)
        ok, rvec, tvec, _ = cv2.solvePnPRansac(obj, img, K, dist, reprojectionError=tol_px,
                                               iterationsCount=500, flags=cv2.SOLVEPNP_SQPNP)
        if ok:
            proj = cv2.projectPoints(obj, rvec, tvec, K, dist)[0][:, 0]
            depth = (obj @ cv2.Rodrigues(rvec)[0].T + tvec.ravel())[:, 2]
            err[px] = np.linalg.norm(proj - img, axis=1) * np.abs(depth) / K[0, 0]
    return err


def _pair_table(session: Session):
    """Every tested pair as arrays (observation a, observation b, disagreement mm), and the
    belt velocity per count (robot frame), or None when no target was touched twice."""
    t, sg = session.touches, session.sightings

    def counts(e2, e1):
        # each pair's own shortest difference: readings of one target lie within half the
        # counter, the session's may not (a 16-bit counter wraps many times in a session)
        return encoder_delta(e2, e1, session.encoder_bits, session.encoder_signed).astype(float)

    i, j = _pairs_within(t.target, t.target, same=True)
    dc = counts(t.encoder[j], t.encoder[i])
    moved = dc != 0
    i, j, dc = i[moved], j[moved], dc[moved]
    if len(i) == 0:
        return None, None
    v = np.median((t.tcp_mm[j] - t.tcp_mm[i]) / dc[:, None], axis=0)
    gap = np.linalg.norm(t.tcp_mm[j] - t.tcp_mm[i] - np.outer(dc, v), axis=1)
    a, b = [t.obs_index[i]], [t.obs_index[j]]
    gaps = [gap]
    s_idx, t_idx = _pairs_within(sg.target, t.target, same=False)
    if len(s_idx):
        robot_pts = t.tcp_mm[t_idx] + np.outer(counts(sg.encoder[s_idx], t.encoder[t_idx]), v)
        err = _camera_errors_mm(session, s_idx, robot_pts, np.random.default_rng(RANSAC_SEED))
        ok = np.isfinite(err)
        a.append(sg.obs_index[s_idx[ok]])
        b.append(t.obs_index[t_idx[ok]])
        gaps.append(err[ok])
    return (np.concatenate(a), np.concatenate(b), np.concatenate(gaps)), v


def _decide(table, session: Session) -> dict:
    """Observation → reason, from the pair table (rule 3 of the module docstring)."""
    a, b, gap = table
    bad = gap > PAIR_TOLERANCE_MM
    n = int(max(a.max(), b.max())) + 1
    n_good = np.bincount(a[~bad], minlength=n) + np.bincount(b[~bad], minlength=n)
    n_bad = np.bincount(a[bad], minlength=n) + np.bincount(b[bad], minlength=n)
    suspects = set(np.flatnonzero((n_bad > 0) & (n_good == 0)).tolist())
    if not suspects:
        return {}
    reading = _reading_of(session)
    offset = dict(zip(reading, np.abs(_relative_readings(session, list(reading.values()))),
                      strict=True))
    spread = max(float(np.median(list(offset.values()))), 1.0)
    odd = {o for o in reading if offset[o] > OUTSIDE_SPREAD * spread}
    out = {}
    for o in sorted(suspects):
        mine = bad & ((a == o) | (b == o))
        partners = np.where(a[mine] == o, b[mine], a[mine]).tolist()
        worst = float(gap[mine].max())
        if len(partners) == 1 and partners[0] in suspects:
            p = partners[0]      # two observations, one of them wrong: which reading is odd?
            if p in odd and o not in odd:
                continue
            if not (o in odd and p not in odd):
                out[o] = (f"its encoder reading disagrees with observation {p} of the same "
                          f"target ({worst:.3g} mm apart); one of the two is wrong")
                continue
        out[o] = (f"its encoder reading disagrees with every other observation of its target "
                  f"(by up to {worst:.3g} mm)")
    return out


def _reading_of(session: Session) -> dict:
    t, sg = session.touches, session.sightings
    return dict(zip(np.r_[t.obs_index, sg.obs_index].tolist(),
                    np.r_[t.encoder, sg.encoder].tolist(), strict=True))


def screen_encoder(session: Session) -> EncoderScreen:
    """Flag observations whose encoder reading is grossly wrong (see the module docstring)."""
    table, v = _pair_table(session)
    if table is None:
        return EncoderScreen(note="no target touched twice at different readings: the encoder "
                                  "readings could not be screened")
    reasons = _decide(table, session)
    for o, why in sorted(reasons.items()):
        log.info("observation %d: %s", o, why)
    return EncoderScreen(sorted(reasons), reasons, v)


def without(session: Session, observations) -> Session:
    """The session without the given observations (session indices); targets unchanged."""
    drop = np.asarray(sorted(observations), dtype=int)
    t, sg = session.touches, session.sightings
    kt, ks = ~np.isin(t.obs_index, drop), ~np.isin(sg.obs_index, drop)
    touches = Touches(*(getattr(t, f)[kt] for f in Touches.__dataclass_fields__))
    sightings = Sightings(*(getattr(sg, f)[ks] for f in Sightings.__dataclass_fields__))
    return replace(session, touches=touches, sightings=sightings)
