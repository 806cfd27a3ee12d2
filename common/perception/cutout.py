"""Cutouts (SPEC 2): each beam's view of its neighbourhood, the networks' input.

For every beam a window of fixed metric width is centred on it, resampled to L ranges and
normalised to the beam's own range. The numbers are those of the release's
``scans_to_cutout`` (fixed, centred, area mode): the numpy version feeds training, the
torch version inference on any device. Both do the geometry in float64 whatever the input
dtype, so they agree to float32 precision: in float32 the fractional beam index of a sample
is off by up to 1e-4 beams, which moves interpolated values across range edges visibly.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt
import torch
from pydantic import BaseModel, ConfigDict, Field

PADDING = 29.99
# Windows of points nearer than this are sized as if at this range (the release's guard).
MIN_WINDOW_RANGE = 0.01
# float32 copies of +-pi lie just outside [-pi, pi].
BEARING_TOLERANCE = 1e-6
# Allowed deviation of a bearing step from the first one, relative to the step.
UNIFORM_TOLERANCE = 1e-3
TWO_PI = 2.0 * math.pi


class CutoutParams(BaseModel):
    """The released configs' values for DROW3 and DR-SPAAM alike."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    fixed: bool = True
    window_width: float = Field(1.0, gt=0.0)
    window_depth: float = Field(0.5, gt=0.0)
    num_cutout_pts: int = Field(56, ge=2, le=512)  # a manifest's: bounded
    padding_val: float = PADDING
    area_mode: bool = True


def sanitize_ranges(
    ranges: npt.ArrayLike, range_min: float, range_max: float, padding: float = PADDING
) -> np.ndarray:
    """No-returns (0, NaN, inf, outside [range_min, range_max]) -> padding; float64, same shape."""
    r = np.asarray(ranges, dtype=np.float64)
    valid = np.isfinite(r) & (r > 0.0) & (r >= range_min) & (r <= range_max)
    return np.where(valid, r, padding)


def _check_bearings(first: float, last: float, max_step_error: float, step: float) -> None:
    """The release wraps sample angles into [-pi, pi), so the scan's bearings must lie there."""
    if not step > 0.0:
        raise ValueError("scan_phi must be ascending")
    if first < -np.pi - BEARING_TOLERANCE or last > np.pi + BEARING_TOLERANCE:
        raise ValueError(
            f"scan_phi spans [{first:.6f}, {last:.6f}], outside [-pi, pi]: shift it by a "
            "constant (cutouts depend only on bearing differences), e.g. centre it on 0"
        )
    if max_step_error > UNIFORM_TOLERANCE * step:
        raise ValueError("scan_phi must be uniformly spaced")


def _check_shapes(scans_shape: tuple[int, ...], phi_shape: tuple[int, ...]) -> None:
    if len(scans_shape) != 2 or scans_shape[1] < 2 or phi_shape != (scans_shape[1],):
        raise ValueError(
            f"scans must be (T, N) with N >= 2 and scan_phi (N,), got {scans_shape} and {phi_shape}"
        )


def _wrap_near(angles: np.ndarray) -> np.ndarray:
    """Wrap angles within a turn of [-pi, pi) into it.

    Bitwise equal to the release's (a + pi) mod 2pi - pi there (a float modulo is exact, and
    so is the one subtraction of 2pi it amounts to), at a sixth of the cost.
    """
    shifted = angles + np.pi
    shifted += TWO_PI * ((shifted < 0.0).astype(np.float64) - (shifted >= TWO_PI))
    return shifted - np.pi


def _sample_indices(
    centres: np.ndarray,
    half: np.ndarray,
    positions: np.ndarray,
    count: int,
    first: float,
    step: float,
) -> np.ndarray:
    """Fractional beam index of samples `positions` (S,) of `count` spread evenly across each
    window: (...) -> (S, ...)."""
    spacing = 2.0 * half / (count - 1)  # (...)
    ramp = positions.reshape((-1,) + (1,) * half.ndim)
    # Bearings lie within [-pi, pi] and half a window within pi/2: a turn suffices.
    angles = _wrap_near(centres - half + ramp * spacing)  # (S, ...)
    return (angles - first) / step


def _window_spans(phi: np.ndarray, half: np.ndarray, count: int, step: float) -> np.ndarray:
    """Windows' spans in beams (T, N), as the release takes them: last minus first sample's
    wrapped index, so negative for windows across +-pi, which never use area sampling."""
    ends = np.array([0.0, count - 1.0])
    k = _sample_indices(phi, half, ends, count, float(phi[0]), step)  # (2, T, N)
    return k[1] - k[0]


def _interpolate(ranges: np.ndarray, k: np.ndarray) -> np.ndarray:
    """Linear interpolation of one scan (N,) at fractional indices k (L, N), clamped to it."""
    last = ranges.size - 1
    k0 = np.clip(np.floor(k), 0, last)  # (L, N)
    k1 = np.minimum(k0 + 1, last)
    weight = np.clip(k - k0, 0.0, 1.0)
    low = ranges[k0.astype(np.int64)]
    high = ranges[k1.astype(np.int64)]
    return low + weight * (high - low)


def _area_average(
    ranges: np.ndarray,
    centres: np.ndarray,
    half: np.ndarray,
    factor: int,
    count: int,
    first: float,
    step: float,
) -> np.ndarray:
    """Area sampling of M windows of one scan (N,): centres and half widths (M,) -> (L, M).

    factor * L nearest-beam samples, each run of `factor` averaged into one value.
    """
    positions = np.arange(factor * count, dtype=np.float64)
    k = _sample_indices(centres, half, positions, factor * count, first, step)  # (sL, M)
    beams = np.rint(np.clip(k, 0, ranges.size - 1)).astype(np.int64)
    return ranges[beams].reshape(count, factor, -1).mean(axis=1)


def _scan_cutouts(
    ranges: np.ndarray,
    phi: np.ndarray,
    dists: np.ndarray,
    half: np.ndarray,
    spans: np.ndarray,
    factor: int,
    p: CutoutParams,
) -> np.ndarray:
    """Normalised cutouts (L, N) of one scan (N,) with its window sizes (N,)."""
    count, first, step = p.num_cutout_pts, float(phi[0]), float(phi[1] - phi[0])
    k = _sample_indices(phi, half, np.arange(count, dtype=np.float64), count, first, step)
    cutout = _interpolate(ranges, k)  # (L, N)
    wide = spans > count
    if p.area_mode and wide.any():
        cutout[:, wide] = _area_average(ranges, phi[wide], half[wide], factor, count, first, step)
    cutout[(k < 0) | (k > ranges.size - 1)] = p.padding_val
    cutout = np.clip(cutout, dists - p.window_depth, dists + p.window_depth)
    return (cutout - dists) / p.window_depth


def scans_to_cutout(
    scans: npt.ArrayLike,
    scan_phi: npt.ArrayLike,
    *,
    fixed: bool = True,
    window_width: float = 1.0,
    window_depth: float = 0.5,
    num_cutout_pts: int = 56,
    padding_val: float = PADDING,
    area_mode: bool = True,
) -> np.ndarray:
    """Scans (T, N), oldest first, no-returns already padded (``sanitize_ranges``), and
    ascending uniform bearings (N,) within [-pi, pi] -> cutouts (N, T, L) float32.

    Samples beyond the scan's bearings are padding; the scan is not wrapped around, except
    that sample angles wrap at +-pi, which joins the ends of a 360-degree scan from -pi.
    """
    p = CutoutParams(
        fixed=fixed,
        window_width=window_width,
        window_depth=window_depth,
        num_cutout_pts=num_cutout_pts,
        padding_val=padding_val,
        area_mode=area_mode,
    )
    s = np.asarray(scans, dtype=np.float64)  # (T, N)
    phi = np.asarray(scan_phi, dtype=np.float64)  # (N,)
    _check_shapes(s.shape, phi.shape)
    step = float(phi[1] - phi[0])
    _check_bearings(float(phi[0]), float(phi[-1]), float(np.abs(np.diff(phi) - step).max()), step)
    if not np.isfinite(s).all():
        raise ValueError("scans must be finite: replace no-returns with sanitize_ranges")
    num_scans, num_beams = s.shape
    count = p.num_cutout_pts

    dists = s if p.fixed else np.broadcast_to(s[-1], s.shape)  # (T, N)
    half = np.arctan(0.5 * p.window_width / np.maximum(dists, MIN_WINDOW_RANGE))  # (T, N)
    spans = _window_spans(phi, half, count, step)  # (T, N)
    # One area factor for the whole call, from the widest window of any scan.
    factor = max(1, math.ceil(spans.max() / count))
    # Scan by scan: the (L, N) temporaries stay in cache, twice as fast as (L, T, N) at T=10.
    out = np.empty((num_beams, num_scans, count), dtype=np.float32)
    for t in range(num_scans):
        out[:, t, :] = _scan_cutouts(s[t], phi, dists[t], half[t], spans[t], factor, p).T
    return out


def _sample_indices_torch(
    centres: torch.Tensor, half: torch.Tensor, count: int, first: torch.Tensor, step: torch.Tensor
) -> torch.Tensor:
    """As ``_sample_indices``: (...) -> (count, ...)."""
    spacing = 2.0 * half / (count - 1)
    ramp = torch.arange(count, dtype=half.dtype, device=half.device)
    ramp = ramp.reshape((count,) + (1,) * half.dim())
    angles = (centres - half + ramp * spacing + math.pi) % TWO_PI - math.pi
    return (angles - first) / step


def _interpolate_torch(
    flat: torch.Tensor, k: torch.Tensor, offsets: torch.Tensor, last: int
) -> torch.Tensor:
    # Cast before clamping: a NaN index then still lands inside the scan.
    k0 = torch.floor(k).long().clamp(0, last)  # (L, T, N)
    k1 = (k0 + 1).clamp(max=last)
    weight = (k - k0).clamp(0.0, 1.0)
    low = torch.take(flat, k0 + offsets)
    high = torch.take(flat, k1 + offsets)
    return low + weight * (high - low)


def _area_average_torch(
    flat: torch.Tensor,
    phi: torch.Tensor,
    half: torch.Tensor,
    wide: torch.Tensor,
    offsets: torch.Tensor,
    factor: int,
    count: int,
) -> torch.Tensor:
    last = phi.numel() - 1
    centres = phi.expand_as(half)[wide]  # (M,)
    k = _sample_indices_torch(centres, half[wide], factor * count, phi[0], phi[1] - phi[0])
    beams = torch.round(k.clamp(0, last)).long()  # (factor * L, M)
    values = torch.take(flat, beams + offsets.expand_as(half)[wide])
    return values.reshape(count, factor, -1).mean(dim=1)


def scans_to_cutout_torch(
    scans: torch.Tensor,
    scan_phi: torch.Tensor,
    *,
    fixed: bool = True,
    window_width: float = 1.0,
    window_depth: float = 0.5,
    num_cutout_pts: int = 56,
    padding_val: float = PADDING,
    area_mode: bool = True,
) -> torch.Tensor:
    """``scans_to_cutout`` in torch on the scans' device: (T, N), (N,) -> (N, T, L) float32.

    The host waits on the device once per call (the area factor sets a shape; the input
    checks ride along) and, when some windows are wide, once more to select them.
    """
    p = CutoutParams(
        fixed=fixed,
        window_width=window_width,
        window_depth=window_depth,
        num_cutout_pts=num_cutout_pts,
        padding_val=padding_val,
        area_mode=area_mode,
    )
    _check_shapes(tuple(scans.shape), tuple(scan_phi.shape))
    s = scans.to(torch.float64)  # (T, N)
    phi = scan_phi.to(device=s.device, dtype=torch.float64)  # (N,)
    num_scans, num_beams = s.shape
    count = p.num_cutout_pts
    first, step = phi[0], phi[1] - phi[0]

    dists = s if p.fixed else s[-1].expand_as(s)  # (T, N)
    half = torch.atan(0.5 * p.window_width / dists.clamp(min=MIN_WINDOW_RANGE))  # (T, N)
    k = _sample_indices_torch(phi, half, count, first, step)  # (L, T, N)
    offsets = torch.arange(num_scans, device=s.device).reshape(num_scans, 1) * num_beams
    flat = s.reshape(-1)
    cutout = _interpolate_torch(flat, k, offsets, num_beams - 1)  # (L, T, N)
    span = k[-1] - k[0]  # (T, N)

    host = torch.stack(
        [
            span.max(),
            torch.isfinite(s).all().to(torch.float64),
            first,
            phi[-1],
            step,
            ((phi[1:] - phi[:-1]) - step).abs().max(),
        ]
    ).tolist()
    max_span, finite, lo, hi, step_host, step_error = host
    _check_bearings(lo, hi, step_error, step_host)
    if not finite:
        raise ValueError("scans must be finite: replace no-returns with sanitize_ranges")

    if p.area_mode and max_span > count:
        wide = span > count
        factor = math.ceil(max_span / count)
        cutout[:, wide] = _area_average_torch(flat, phi, half, wide, offsets, factor, count)

    cutout = cutout.masked_fill((k < 0) | (k > num_beams - 1), p.padding_val)
    cutout = torch.clamp(cutout, dists - p.window_depth, dists + p.window_depth)
    normalised = (cutout - dists) / p.window_depth
    return normalised.permute(2, 1, 0).to(torch.float32).contiguous()
