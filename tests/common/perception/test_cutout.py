import inspect
import math

import numpy as np
import pytest
import torch

from common.perception.cutout import (
    PADDING,
    CutoutParams,
    sanitize_ranges,
    scans_to_cutout,
    scans_to_cutout_torch,
)
from common.sim.scenarios import jrdb_like
from common.sim.simulation import simulate_frames

W, D, L = 1.0, 0.5, 56


def reference_cutouts(scans: np.ndarray, phi: np.ndarray, fixed: bool = True) -> np.ndarray:
    """SPEC 2 window by window, written independently of the module."""
    num_scans, num_beams = scans.shape
    step = phi[1] - phi[0]

    def indices(i: int, t: int, count: int) -> np.ndarray:
        d = scans[t, i] if fixed else scans[-1, i]
        half = math.atan(0.5 * W / max(d, 0.01))
        angles = np.linspace(phi[i] - half, phi[i] + half, count)
        angles = (angles + np.pi) % (2 * np.pi) - np.pi
        return (angles - phi[0]) / step

    spans = {
        (i, t): (k := indices(i, t, L))[-1] - k[0]
        for i in range(num_beams)
        for t in range(num_scans)
    }
    factor = math.ceil(max(spans.values()) / L)
    out = np.empty((num_beams, num_scans, L))
    for (i, t), span in spans.items():
        d = scans[t, i] if fixed else scans[-1, i]
        row = scans[t]
        k = indices(i, t, L)
        if span > L:
            nearest = np.rint(np.clip(indices(i, t, factor * L), 0, num_beams - 1)).astype(int)
            values = row[nearest].reshape(L, factor).mean(axis=1)
        else:
            values = np.interp(k, np.arange(num_beams), row)
        values[(k < 0) | (k > num_beams - 1)] = PADDING
        out[i, t] = (np.clip(values, d - D, d + D) - d) / D
    return out


def fov_phi(num_beams: int, fov: float) -> np.ndarray:
    return np.linspace(-fov / 2, fov / 2, num_beams)


def panorama_phi(num_beams: int) -> np.ndarray:
    """A 360-degree scan as sensors report it: from -pi, one step short of +pi."""
    return -np.pi + np.arange(num_beams) * (2 * np.pi / num_beams)


def random_scans(rng: np.random.Generator, num_scans: int, num_beams: int) -> np.ndarray:
    # Log-uniform: plenty of near points, whose windows are wide enough for area sampling.
    scans = np.exp(rng.uniform(np.log(0.05), np.log(6.0), (num_scans, num_beams)))
    scans[rng.random(scans.shape) < 0.15] = PADDING
    return scans


@pytest.mark.parametrize("fixed", [True, False])
@pytest.mark.parametrize("panorama", [True, False])
def test_matches_the_spec_window_by_window(fixed: bool, panorama: bool) -> None:
    rng = np.random.default_rng(3)
    num_beams = 180
    phi = panorama_phi(num_beams) if panorama else fov_phi(num_beams, np.radians(225))
    scans = random_scans(rng, 2, num_beams)
    got = scans_to_cutout(scans, phi, fixed=fixed)
    np.testing.assert_allclose(got, reference_cutouts(scans, phi, fixed), atol=1e-6)
    assert not np.array_equal(got, scans_to_cutout(scans, phi, fixed=fixed, area_mode=False))


def test_output_is_float32_n_t_l_in_unit_range() -> None:
    scans = random_scans(np.random.default_rng(0), 3, 200)
    out = scans_to_cutout(scans.astype(np.float32), fov_phi(200, 3.0))
    assert out.shape == (200, 3, L) and out.dtype == np.float32 and out.flags.c_contiguous
    assert out.min() >= -1.0 and out.max() <= 1.0


def test_defaults_are_the_released_config() -> None:
    defaults = {
        name: p.default
        for name, p in inspect.signature(scans_to_cutout).parameters.items()
        if p.kind is inspect.Parameter.KEYWORD_ONLY
    }
    assert defaults == CutoutParams().model_dump()
    assert defaults == {
        name: p.default
        for name, p in inspect.signature(scans_to_cutout_torch).parameters.items()
        if p.kind is inspect.Parameter.KEYWORD_ONLY
    }


def test_sanitize_maps_every_kind_of_no_return_to_padding() -> None:
    raw = np.array([0.0, np.nan, np.inf, -np.inf, -1.0, 0.04, 0.05, 3.0, 29.5, 29.6])
    np.testing.assert_array_equal(
        sanitize_ranges(raw, range_min=0.05, range_max=29.5),
        [PADDING] * 6 + [0.05, 3.0, 29.5, PADDING],
    )
    assert sanitize_ranges(np.array([0.0]), 0.0, 10.0)[0] == PADDING


def test_no_returns_in_and_around_a_window() -> None:
    num_beams = 400
    phi = fov_phi(num_beams, np.radians(200))
    scan = np.full(num_beams, 2.0)
    scan[200:206] = PADDING
    scan[300] = PADDING
    out = scans_to_cutout(scan[None], phi)[:, 0]
    # A wall beam beside the gap sees the gap as far background, clipped to +1, and the
    # wall again beyond it.
    beside = out[199]
    assert beside[: L // 2].max() == 0.0 and beside.max() == 1.0 and beside[-1] == 0.0
    # A no-return beam is centred on 29.99 with a narrow window: inside the wide gap it
    # sees only the gap; alone in the wall, only the wall, clipped to -1.
    np.testing.assert_array_equal(out[203], 0.0)
    np.testing.assert_array_equal(out[300], -1.0)
    np.testing.assert_array_equal(out[100], 0.0)


def test_partial_fov_ends_are_padded_out_of_bounds() -> None:
    num_beams = 450
    phi = fov_phi(num_beams, np.radians(0.5) * (num_beams - 1))
    out = scans_to_cutout(np.full((1, num_beams), 3.0), phi)[:, 0]
    # The first beam's window: its first half lies before the scan, padding -> +1.
    np.testing.assert_array_equal(out[0, : L // 2], 1.0)
    np.testing.assert_array_equal(out[0, L // 2 :], 0.0)
    np.testing.assert_array_equal(out[-1, : L // 2], 0.0)
    np.testing.assert_array_equal(out[-1, L // 2 :], 1.0)
    np.testing.assert_array_equal(out[20:-20], 0.0)


def test_panorama_window_wraps_to_the_other_end_except_the_missing_step() -> None:
    num_beams = 360
    phi = panorama_phi(num_beams)
    scan = np.full(num_beams, 3.0)
    scan[-15:] = 3.2  # the last beams, just counter-clockwise of -pi
    out = scans_to_cutout(scan[None], phi)[0, 0]
    half = math.atan(0.5 * W / 3.0)
    angles = phi[0] - half + np.arange(L) * (2 * half / (L - 1))
    step = phi[1] - phi[0]
    from_end = angles < -np.pi - step
    # Between the last beam (pi - step) and +pi there is no beam: out of bounds.
    gap = (angles > -np.pi - step) & (angles < -np.pi)
    assert from_end.sum() > 10 and gap.sum() > 0
    np.testing.assert_allclose(out[from_end], 0.4, atol=1e-6)
    np.testing.assert_array_equal(out[gap], 1.0)
    np.testing.assert_array_equal(out[angles >= -np.pi], 0.0)


def test_release_style_panorama_from_minus_pi_to_pi_has_no_gap() -> None:
    num_beams = 361
    phi = np.linspace(-np.pi, np.pi, num_beams)  # the release's JRDB bearings
    out = scans_to_cutout(np.full((1, num_beams), 3.0), phi)
    np.testing.assert_allclose(out, 0.0, atol=1e-6)


def test_window_across_the_seam_never_uses_area_sampling() -> None:
    rng = np.random.default_rng(1)
    num_beams = 360
    phi = panorama_phi(num_beams)
    scan = rng.uniform(0.3, 0.6, num_beams)  # near everywhere: every window is wide
    with_area = scans_to_cutout(scan[None], phi)[:, 0]
    linear = scans_to_cutout(scan[None], phi, area_mode=False)[:, 0]
    # Across +-pi the last index is below the first: the span is negative, so linear.
    np.testing.assert_array_equal(with_area[0], linear[0])
    np.testing.assert_array_equal(with_area[-1], linear[-1])
    assert np.abs(with_area[180] - linear[180]).max() > 0.05


def test_area_mode_averages_near_windows_with_one_factor_for_the_call() -> None:
    rng = np.random.default_rng(2)
    num_beams = 450
    step = np.radians(0.5)
    phi = fov_phi(num_beams, step * (num_beams - 1))
    scan = np.full(num_beams, 8.0)
    # Near clutter around beam 100 (1.0 m: a window of 106 beams), the nearest at 0.7 m
    # (142 beams): a factor of 3.
    scan[40:160] = 1.0 + rng.uniform(-0.3, 0.3, 120)
    scan[100] = 1.0
    alone = scans_to_cutout(scan[None], phi)[100, 0]
    np.testing.assert_allclose(alone, reference_cutouts(scan[None], phi)[100, 0], atol=1e-6)
    assert np.abs(alone - scans_to_cutout(scan[None], phi, area_mode=False)[100, 0]).max() > 0.05

    # A person 0.2 m away at beam 350, far outside beam 100's window, raises the factor to
    # ceil(273 / 56) = 5 for every wide window of the call, beam 100's included.
    scan[345:356] = 0.2
    together = scans_to_cutout(scan[None], phi)[100, 0]
    np.testing.assert_allclose(together, reference_cutouts(scan[None], phi)[100, 0], atol=1e-6)
    assert np.abs(together - alone).max() > 0.01
    # Windows narrower than L stay linear whatever the factor.
    far = scans_to_cutout(scan[None], phi)[250, 0]
    np.testing.assert_array_equal(far, scans_to_cutout(scan[None], phi, area_mode=False)[250, 0])


def test_not_fixed_sizes_and_centres_every_window_on_the_newest_scan() -> None:
    num_beams = 300
    phi = fov_phi(num_beams, 3.0)
    newest = np.full(num_beams, 2.0)
    scans = np.stack([newest + 0.1, newest])
    moving = scans_to_cutout(scans, phi, fixed=False)
    np.testing.assert_allclose(moving[30:-30, 0], 0.2, atol=1e-6)  # 0.1 m / D
    np.testing.assert_allclose(moving[30:-30, 1], 0.0, atol=1e-6)
    np.testing.assert_allclose(scans_to_cutout(scans, phi, fixed=True)[30:-30], 0.0, atol=1e-6)
    # Window sizes come from the newest scan too: a near newest point widens scan 0's window.
    scans[1, 150] = 0.4
    assert not np.allclose(
        scans_to_cutout(scans, phi, fixed=False)[150, 0],
        scans_to_cutout(scans, phi, fixed=True)[150, 0],
    )


def jrdb_like_scans() -> tuple[np.ndarray, np.ndarray]:
    frames = simulate_frames(jrdb_like(), seed=5, seconds=0.3)
    scan = frames[0].scan
    scans = np.stack(
        [sanitize_ranges(f.scan.ranges, scan.range_min, scan.range_max) for f in frames]
    )
    return scans.astype(np.float32), scan.angles()


@pytest.mark.parametrize("fixed", [True, False])
def test_torch_agrees_with_numpy_on_a_simulated_panorama(fixed: bool) -> None:
    scans, phi = jrdb_like_scans()
    scans[:, 3:9] = 0.25  # someone right at the robot, across the seam
    scans[:, 500:506] = 0.3  # and in front of it: area mode
    expected = scans_to_cutout(scans, phi, fixed=fixed)
    got = scans_to_cutout_torch(torch.from_numpy(scans), torch.from_numpy(phi), fixed=fixed)
    assert got.dtype == torch.float32 and got.shape == expected.shape
    np.testing.assert_allclose(got.numpy(), expected, atol=1e-5)


@pytest.mark.parametrize("seed", range(4))
def test_torch_agrees_with_numpy_on_random_scans(seed: int) -> None:
    rng = np.random.default_rng(seed)
    num_beams = int(rng.integers(50, 500))
    phi = (panorama_phi if seed % 2 else lambda n: fov_phi(n, 3.5))(num_beams)
    scans = random_scans(rng, 3, num_beams).astype(np.float32)
    expected = scans_to_cutout(scans, phi.astype(np.float32))
    got = scans_to_cutout_torch(torch.from_numpy(scans), torch.from_numpy(phi).float())
    np.testing.assert_allclose(got.numpy(), expected, atol=1e-5)


@pytest.mark.parametrize("cutout", [scans_to_cutout, scans_to_cutout_torch])
def test_rejects_inputs_the_release_would_mangle(cutout: object) -> None:
    def call(scans: np.ndarray, phi: np.ndarray) -> object:
        if cutout is scans_to_cutout_torch:
            return scans_to_cutout_torch(torch.from_numpy(scans), torch.from_numpy(phi))
        return scans_to_cutout(scans, phi)

    scans = np.full((1, 100), 2.0)
    from_zero = np.arange(100) * (2 * np.pi / 100)  # wrapping would scatter half the scan
    with pytest.raises(ValueError, match=r"\[-pi, pi\]"):
        call(scans, from_zero)
    with pytest.raises(ValueError, match="ascending"):
        call(scans, fov_phi(100, 3.0)[::-1].copy())
    with pytest.raises(ValueError, match="uniformly"):
        call(scans, np.sort(np.random.default_rng(0).uniform(-3, 3, 100)))
    with pytest.raises(ValueError, match="finite"):
        call(np.where(np.arange(100) == 5, np.nan, scans), fov_phi(100, 3.0))
    with pytest.raises(ValueError, match=r"\(T, N\)"):
        call(scans, fov_phi(99, 3.0))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_torch_runs_on_cuda_and_agrees() -> None:
    scans, phi = jrdb_like_scans()
    scans[:, 500:506] = 0.3
    got = scans_to_cutout_torch(torch.from_numpy(scans).cuda(), torch.from_numpy(phi).cuda())
    assert got.device.type == "cuda"
    np.testing.assert_allclose(got.cpu().numpy(), scans_to_cutout(scans, phi), atol=1e-5)
