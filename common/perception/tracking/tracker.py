"""Multi-person tracking: a constant-velocity Kalman filter per track in the odometry frame,
gated Hungarian assignment on the Mahalanobis distance, birth after M of N hits, death
after a miss time.

``Tracker.step`` takes one scan's detections (in the scan frame) with the LiDAR's pose in
the odometry frame and the scan's stamp: the filter predicts over the real time since the
previous detected scan, so scans the detector dropped only lengthen one prediction.

A track is ``tentative`` from its first detection until ``confirm_hits`` of its first
``confirm_window`` scans had a detection (then ``confirmed``; a tentative track that does
not make it is deleted, which is what keeps single-scan false positives out of the
tracks); a confirmed track without a detection in a scan is ``lost`` (it coasts on its
velocity, its covariance growing) and confirmed again when one is assigned; any track
whose last detection is older than ``max_miss_s`` is deleted.

Assignment cost is the detection's negative log-likelihood under the track's predicted
position, ``d^2 + ln det S`` (``d`` the Mahalanobis distance, ``S`` the innovation
covariance): plain ``d^2`` would favour the loosest tracks (a lost track's wide ``S``
makes every detection look near). Pairs outside the chi-square gate or farther than
``max_distance_m`` are never assigned.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator
from scipy.optimize import linear_sum_assignment

from common.perception.tracking import kalman
from common.perception.tracking.motion import (
    Pose2D,
    covariances_to_scan,
    to_odom,
    to_scan,
    vectors_to_scan,
)

TrackState = Literal["tentative", "confirmed", "lost"]
STATES: tuple[TrackState, ...] = ("tentative", "confirmed", "lost")
TENTATIVE, CONFIRMED, LOST = 0, 1, 2  # codes in Tracks.states: indices into STATES
_INFEASIBLE = 1e9  # assignment cost of a pair outside the gate
NS = 1_000_000_000


class TrackingError(ValueError):
    """Input the tracker refuses (non-finite detections or pose, time going backwards);
    its tracks are left as they were."""


class TrackerParams(BaseModel):
    """Every setting of the tracker and its default."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    min_score: float = Field(
        default=0.5, ge=0.0, le=1.0, description="detections scored below are not tracked"
    )
    measurement_std_m: float = Field(
        default=0.12, gt=0.0, description="a detection's position error (per axis)"
    )
    acceleration_psd: float = Field(
        default=2.0, gt=0.0, description="white acceleration, m^2/s^3: how fast people turn"
    )
    birth_velocity_std: float = Field(
        default=1.5, gt=0.0, description="m/s, a new track's velocity spread (walking pace)"
    )
    gate_chi2: float = Field(
        default=9.21, gt=0.0, description="Mahalanobis gate, d^2 (9.21: 99 % with 2 dof)"
    )
    max_distance_m: float = Field(
        default=1.0, gt=0.0, description="never assign a detection farther than this"
    )
    confirm_hits: int = Field(default=3, ge=1, description="birth: M hits ...")
    confirm_window: int = Field(default=5, ge=1, le=32, description="... of the first N scans")
    max_miss_s: float = Field(
        default=1.0, gt=0.0, description="death: no detection for this long (sensor time)"
    )
    score_smoothing: float = Field(
        default=0.5, gt=0.0, le=1.0, description="weight of a new detection's score"
    )
    max_tracks: int = Field(default=256, ge=1, description="births beyond are not made")

    @model_validator(mode="after")
    def _reachable(self) -> TrackerParams:
        if self.confirm_hits > self.confirm_window:
            raise ValueError(
                f"confirm_hits {self.confirm_hits} > confirm_window {self.confirm_window}"
            )
        return self


@dataclass(frozen=True, eq=False)  # eq on arrays is ambiguous
class Tracks:
    """The tracks after one scan, in the odometry frame, with the scan's LiDAR pose."""

    stamp_ns: int
    pose: Pose2D
    ids: np.ndarray  # (T,) int64, unique, never reused
    states: np.ndarray  # (T,) int8, index into STATES
    scores: np.ndarray  # (T,) float64, smoothed detection scores, decaying while missed
    x: np.ndarray  # (T, 4) float64, [x, y, vx, vy] in the odometry frame
    covariance: np.ndarray  # (T, 4, 4) float64
    detection_track: np.ndarray  # (D,) int64, track id each input detection went to, -1: none

    def __len__(self) -> int:
        return len(self.ids)

    @property
    def reported(self) -> np.ndarray:
        """(T,) bool: confirmed or lost, what outputs show (tentative ones may be noise)."""
        return self.states != TENTATIVE

    def state_names(self) -> list[TrackState]:
        return [STATES[s] for s in self.states.tolist()]

    def in_scan_frame(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Positions (T, 2), ground velocities (T, 2) and covariances (T, 4, 4) in the scan
        frame of this scan (velocities are over the ground, in the scan's axes)."""
        return (
            to_scan(self.x[:, :2], self.pose),
            vectors_to_scan(self.x[:, 2:], self.pose),
            covariances_to_scan(self.covariance, self.pose),
        )


class Tracker:
    """Tracks of one sensor stream; feed it every detected scan in time order."""

    def __init__(self, params: TrackerParams | None = None) -> None:
        self.params = TrackerParams() if params is None else params
        self._next_id = 1
        self._clear()

    def __len__(self) -> int:
        return len(self._ids)

    @property
    def last_stamp_ns(self) -> int | None:
        """The stamp of the last scan stepped (None: none since the start or a reset)."""
        return self._stamp_ns

    def reset(self) -> None:
        """Forget every track (a new sensor stream); ids keep counting up."""
        self._clear()

    def _clear(self) -> None:
        self._stamp_ns: int | None = None
        self._ids = np.zeros(0, dtype=np.int64)
        self._x = np.zeros((0, 4))
        self._p = np.zeros((0, 4, 4))
        self._state = np.zeros(0, dtype=np.int8)
        self._score = np.zeros(0)
        self._last_hit_ns = np.zeros(0, dtype=np.int64)
        self._hits = np.zeros(0, dtype=np.int64)  # scans with a detection since birth
        self._steps = np.zeros(0, dtype=np.int64)  # scans since birth, birth included

    def step(self, stamp_ns: int, xy: np.ndarray, scores: np.ndarray, pose: Pose2D) -> Tracks:
        """One scan's detections (D, 2) in the scan frame with scores (D,), the LiDAR's
        pose in the odometry frame; TrackingError (nothing changed) on bad input."""
        xy, scores = _checked(stamp_ns, xy, scores, pose, self._stamp_ns)
        params = self.params
        if self._stamp_ns is not None and len(self._ids):
            dt = (stamp_ns - self._stamp_ns) / NS
            self._x, self._p = kalman.predict(self._x, self._p, dt, params.acceleration_psd)
        self._stamp_ns = stamp_ns
        usable = np.flatnonzero(scores >= params.min_score)  # (D',)
        z = to_odom(xy[usable], pose)  # (D', 2)
        rows, cols, s_inv = self._assign(z)
        hit = np.zeros(len(self._ids), dtype=bool)
        hit[rows] = True
        self._apply_hits(rows, s_inv[rows], z[cols], scores[usable[cols]], stamp_ns)
        self._advance_states(hit)
        self._apply_misses(~hit)
        detection_track = np.full(len(xy), -1, dtype=np.int64)
        detection_track[usable[cols]] = self._ids[rows]
        self._delete_dead(stamp_ns)
        taken = np.zeros(len(z), dtype=bool)
        taken[cols] = True
        unmatched = np.flatnonzero(~taken)
        unmatched = unmatched[np.argsort(-scores[usable[unmatched]], kind="stable")]
        born = self._birth(z[unmatched], scores[usable[unmatched]], stamp_ns)
        detection_track[usable[unmatched[: len(born)]]] = born
        return self._snapshot(stamp_ns, pose, detection_track)

    # ------------------------------------------------------------ the steps

    def _assign(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Track rows (M,) and detection columns (M,) assigned to each other, and the
        innovation inverses (T, 2, 2) of all tracks."""
        params = self.params
        s_inv, det = kalman.innovation_inverse(self._p, params.measurement_std_m)
        empty = np.zeros(0, dtype=np.int64)
        if not len(self._ids) or not len(z):
            return empty, empty, s_inv
        dx, dy = kalman.residuals(self._x, z)  # (T, D), (T, D)
        d2 = kalman.mahalanobis_sq(dx, dy, s_inv)  # (T, D)
        max_gap = params.max_distance_m
        feasible = (d2 <= params.gate_chi2) & (dx * dx + dy * dy <= max_gap * max_gap)
        if not feasible.any():
            return empty, empty, s_inv
        cost = np.where(feasible, d2 + np.log(det)[:, None], _INFEASIBLE)  # (T, D)
        rows, cols = linear_sum_assignment(cost)
        keep = feasible[rows, cols]
        return rows[keep].astype(np.int64), cols[keep].astype(np.int64), s_inv

    def _apply_hits(
        self,
        rows: np.ndarray,
        s_inv: np.ndarray,
        z: np.ndarray,
        scores: np.ndarray,
        stamp_ns: int,
    ) -> None:
        if not len(rows):
            return
        self._x[rows], self._p[rows] = kalman.update(self._x[rows], self._p[rows], s_inv, z)
        a = self.params.score_smoothing
        self._score[rows] = (1.0 - a) * self._score[rows] + a * scores
        self._last_hit_ns[rows] = stamp_ns

    def _advance_states(self, hit: np.ndarray) -> None:
        # A tentative track lives at most confirm_window scans, so its hits since birth
        # are its hits in the first N scans: M of N without a sliding window.
        self._hits += hit
        self._steps += 1
        confirmable = (self._state == TENTATIVE) & (self._hits >= self.params.confirm_hits)
        self._state[confirmable] = CONFIRMED
        self._state[(self._state != TENTATIVE) & hit] = CONFIRMED
        self._state[(self._state == CONFIRMED) & ~hit] = LOST

    def _apply_misses(self, missed: np.ndarray) -> None:
        self._score[missed] *= 1.0 - self.params.score_smoothing

    def _delete_dead(self, stamp_ns: int) -> None:
        params = self.params
        stale = (stamp_ns - self._last_hit_ns) > round(params.max_miss_s * NS)
        unconfirmed = (self._state == TENTATIVE) & (self._steps >= params.confirm_window)
        keep = ~(stale | unconfirmed)
        if keep.all():
            return
        self._ids, self._x, self._p = self._ids[keep], self._x[keep], self._p[keep]
        self._state, self._score = self._state[keep], self._score[keep]
        self._last_hit_ns, self._hits = self._last_hit_ns[keep], self._hits[keep]
        self._steps = self._steps[keep]

    def _birth(self, z: np.ndarray, scores: np.ndarray, stamp_ns: int) -> np.ndarray:
        """New tentative tracks (ids (B,)) at unassigned detections z (B', 2), the best
        scored first while there is room."""
        params = self.params
        room = max(params.max_tracks - len(self._ids), 0)
        z, scores = z[:room], scores[:room]
        count = len(z)
        ids = np.arange(self._next_id, self._next_id + count, dtype=np.int64)
        if not count:
            return ids
        self._next_id += count
        x, p = kalman.initial_state(z, params.measurement_std_m, params.birth_velocity_std)
        state = CONFIRMED if params.confirm_hits == 1 else TENTATIVE
        self._ids = np.concatenate([self._ids, ids])
        self._x, self._p = np.concatenate([self._x, x]), np.concatenate([self._p, p])
        self._state = np.concatenate([self._state, np.full(count, state, dtype=np.int8)])
        self._score = np.concatenate([self._score, scores.astype(np.float64)])
        self._last_hit_ns = np.concatenate(
            [self._last_hit_ns, np.full(count, stamp_ns, dtype=np.int64)]
        )
        self._hits = np.concatenate([self._hits, np.ones(count, dtype=np.int64)])
        self._steps = np.concatenate([self._steps, np.ones(count, dtype=np.int64)])
        return ids

    def _snapshot(self, stamp_ns: int, pose: Pose2D, detection_track: np.ndarray) -> Tracks:
        return Tracks(
            stamp_ns=stamp_ns,
            pose=pose,
            ids=self._ids.copy(),
            states=self._state.copy(),
            scores=self._score.copy(),
            x=self._x.copy(),
            covariance=self._p.copy(),
            detection_track=detection_track,
        )


def _checked(
    stamp_ns: int, xy: np.ndarray, scores: np.ndarray, pose: Pose2D, last_ns: int | None
) -> tuple[np.ndarray, np.ndarray]:
    """Detections as float64 (D, 2), (D,); TrackingError when they cannot be tracked."""
    xy = np.asarray(xy, dtype=np.float64)
    scores = np.asarray(scores, dtype=np.float64).reshape(-1)  # (D,)
    if xy.size == 0:
        xy = xy.reshape(0, 2)
    if xy.ndim != 2 or xy.shape[1] != 2 or len(xy) != len(scores):
        raise TrackingError(f"detections of shape {xy.shape} with {len(scores)} scores")
    if not (np.isfinite(xy).all() and np.isfinite(scores).all()):
        raise TrackingError("non-finite detections")
    if not np.isfinite(pose).all():
        raise TrackingError(f"non-finite pose {pose}")
    if last_ns is not None and stamp_ns <= last_ns:
        raise TrackingError(f"scan at {stamp_ns} ns is not after the previous ({last_ns} ns)")
    return xy, scores
