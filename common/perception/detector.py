"""The detector facade: a real scan in, people out (REP-103, with scores).

It applies SPEC section 1 on the way in: no-returns become the padding value, beams are
fed in the order the model was trained with, any ``angle_min`` works (the scan is
re-centred on 0, which cutouts and the network cannot see: they are rotation
invariant). What a model sees of earlier scans is kept across calls and reset when the
scan geometry or the model changes: DR-SPAAM's memory, and a stateless model over T > 1
scans (DROW3) the last T - 1 scans, which it takes with the newest as training did. A
keyframe's history (``Frame.history``, ``Detector.frame_outputs``) stands in for the scans
the detector did not see. ``swap`` installs new weights between two calls without a pause.

Networks take either a cutout per beam (DROW3, DR-SPAAM) or the scan in polar form, its
ranges and bearings (the student, ``LoadedModel.network_input``; it uses the bearings'
step only, so it is rotation invariant too); post-processing is the same for all.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, NamedTuple, Protocol

import numpy as np
import torch

from common.data.frame import Frame, Scan
from common.machine import CpuFeatures, cpu_features
from common.perception.cutout import CutoutParams, sanitize_ranges, scans_to_cutout_torch
from common.perception.detection import postprocess
from common.perception.int8 import REMEDY as INT8_REMEDY
from common.perception.int8 import read_int8
from common.perception.models import DROW3, DRSPAAM, Network, Student
from common.perception.models.checkpoints import DRSPAAMParams, NetworkInput
from common.perception.models.fast import compile_for_inference
from common.perception.models.student_fast import FastStudent
from common.perception.onnx_backend import (
    OnnxError,
    check_onnx_path,
    export_onnx,
    has_onnx,
    onnx_step,
    read_onnx,
)
from common.perception.weights import (
    ANGLE_TOLERANCE,
    BeamOrder,
    Manifest,
    ScanGeometry,
    load_weights,
)

FULL_CIRCLE_TOLERANCE = 1.5  # beams: a scan this close to 360 degrees counts as panoramic


@dataclass(frozen=True)
class ScanDetections:
    """People found in one scan, in the scan's REP-103 frame."""

    stamp_ns: int
    xy: np.ndarray  # (D, 2) float32, sorted by score, descending
    scores: np.ndarray  # (D,) float32
    instance_mask: np.ndarray  # (N,) int32, per input beam: 1 + index of its detection, 0 none
    model_version: str


class BeamOutputs(NamedTuple):
    """A network's outputs for one scan, per beam in the network's view (its beam order)."""

    ranges: np.ndarray  # (N,) float32, padded, network beam order
    phi: np.ndarray  # (N,) float64, ascending, centred on 0
    offset: float  # rad, rotates network-frame positions back (``to_scan_frame``)
    prob: np.ndarray  # (N,) float32 person probability
    reg: np.ndarray  # (N, 2) float32 canonical offsets
    beam_order: BeamOrder
    version: str


class Runner(Protocol):
    """Runs a network on one call's input; DR-SPAAM runners carry an explicit state."""

    def __call__(
        self, x: torch.Tensor, state: torch.Tensor | None, /
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """One scan's cutouts (N, L), the cutouts (N, T, L) of T scans oldest first (a
        stateless model over T > 1 scans), or the polar scan (2, N) -> cls_prob (N,),
        reg (N, 2), new state (None when stateless)."""
        ...


@dataclass(frozen=True)
class LoadedModel:
    """A ready-to-run model: its runner and what it needs to be fed correctly."""

    runner: Runner
    cutout: CutoutParams
    beam_order: BeamOrder
    version: str
    panoramic_only: bool = False  # DR-SPAAM with wrapped attention needs a 360-degree scan
    network_input: NetworkInput = "cutouts"  # the student takes the scan in polar form (2, N)
    num_scans: int = 1  # T of the manifest: the newest scan and T - 1 before it
    recurrent: bool = False  # DR-SPAAM: one scan a call, the runner's state carries the rest

    @property
    def scans_per_call(self) -> int:
        """Scans the runner takes at once: T for a stateless model, 1 for a recurrent one."""
        return 1 if self.recurrent else self.num_scans

    @property
    def sees_earlier_scans(self) -> bool:
        """Whether its outputs on a scan depend on the scans before it."""
        return self.recurrent or self.num_scans > 1


class StreamKey(NamedTuple):
    """What must stay the same for what a detector keeps of earlier scans to stay
    meaningful."""

    beams: int
    angle_min: float
    angle_increment: float

    @staticmethod
    def of(scan: Scan) -> StreamKey:
        return StreamKey(len(scan.ranges), scan.angle_min, scan.angle_increment)

    @property
    def is_full_circle(self) -> bool:
        span = self.beams * self.angle_increment
        return abs(span - 2 * math.pi) < FULL_CIRCLE_TOLERANCE * self.angle_increment


class ScanError(ValueError):
    """A scan the detector cannot use as it is."""


def check_scan(scan: Scan, expected: ScanGeometry | None) -> None:
    """Clear errors for scans that would silently give wrong detections."""
    n = len(scan.ranges)
    if scan.ranges.ndim != 1 or n < 2:
        raise ScanError(f"a scan needs a 1-D array of at least 2 ranges, got {scan.ranges.shape}")
    if not (math.isfinite(scan.angle_min) and math.isfinite(scan.angle_increment)):
        raise ScanError("scan angles must be finite")
    if scan.angle_increment <= 0:
        raise ScanError(
            f"angle_increment must be positive (got {scan.angle_increment}); "
            "reverse a clockwise scan's ranges and negate its angles"
        )
    if (n - 1) * scan.angle_increment > 2 * math.pi + 1e-6:
        raise ScanError(f"{n} beams at {scan.angle_increment} rad span more than 360 degrees")
    if expected is not None and not _matches(scan, expected):
        raise ScanError(
            f"scan of {n} beams from {scan.angle_min:.6f} rad every {scan.angle_increment:.6f} "
            f"rad does not match the configured LiDAR ({expected.beams} beams from "
            f"{expected.angle_min:.6f} every {expected.angle_increment:.6f}): wrong driver "
            "settings, or another sensor on this topic?"
        )


def _matches(scan: Scan, expected: ScanGeometry) -> bool:
    return (
        len(scan.ranges) == expected.beams
        and abs(scan.angle_min - expected.angle_min) < ANGLE_TOLERANCE
        and abs(scan.angle_increment - expected.angle_increment) < ANGLE_TOLERANCE
    )


def network_view(
    scan: Scan, beam_order: BeamOrder, padding: float
) -> tuple[np.ndarray, np.ndarray, float]:
    """Ranges (N,) and ascending angles (N,) as the network expects them, and the offset.

    The scan is re-centred on 0 so that every angle lies in [-pi, pi) as the cutouts
    require; ``offset`` rotates results back. A clockwise model gets the beams reversed
    and mirrored angles.
    """
    ranges = sanitize_ranges(scan.ranges, scan.range_min, scan.range_max, padding)
    n = len(ranges)
    half_span = 0.5 * (n - 1) * scan.angle_increment
    offset = scan.angle_min + half_span
    phi = -half_span + np.arange(n) * scan.angle_increment  # (N,) ascending, centred
    if beam_order == "cw":
        ranges = ranges[::-1].copy()
    return ranges.astype(np.float32), phi, float(offset)


def model_input(
    ranges: np.ndarray,
    phi: np.ndarray,
    cutout: CutoutParams,
    network_input: NetworkInput,
    device: torch.device | str = "cpu",
) -> torch.Tensor:
    """What the network takes for one scan's ``network_view`` ranges (N,) at bearings phi
    (N,): the scan in polar form (2, N) (the student) or a cutout per beam (N, L); for the
    views (T, N) of T scans of a stream, oldest first, their cutouts (N, T, L)."""
    if network_input == "polar":
        return torch.from_numpy(polar_scan(ranges, phi)).to(device)
    r_t = torch.from_numpy(ranges).to(device)  # (N,) or (T, N)
    phi_t = torch.from_numpy(phi).to(device)  # (N,)
    if r_t.dim() == 1:
        return scans_to_cutout_torch(r_t.unsqueeze(0), phi_t, **cutout.model_dump())[:, 0]
    return scans_to_cutout_torch(r_t, phi_t, **cutout.model_dump())  # (N, T, L)


def polar_scan(ranges: np.ndarray, phi: np.ndarray) -> np.ndarray:
    """A scan's ranges (N,) and bearings (N,) as the student's input (2, N) float32: the
    facade's and training's one layout of it."""
    return np.stack([ranges, phi]).astype(np.float32)


def stacked_views(views: Sequence[np.ndarray], count: int) -> np.ndarray:
    """The newest ``count`` of a stream's network views (N,), oldest first, as (T, N): at a
    stream's start the oldest there is repeats, as the release does; training stacks its
    samples with this too (``TrainingSet.sample``)."""
    newest = list(views[-count:])
    return np.stack([newest[0]] * (count - len(newest)) + newest)  # (T, N)


def to_scan_frame(xy_net: np.ndarray, beam_order: BeamOrder, offset: float) -> np.ndarray:
    """Network-frame positions (D, 2) -> REP-103 positions in the scan's frame (D, 2)."""
    xy = xy_net.astype(np.float64)
    if beam_order == "cw":
        xy = xy * np.array([1.0, -1.0])
    c, s = math.cos(offset), math.sin(offset)
    return (xy @ np.array([[c, s], [-s, c]])).astype(np.float32)


class StreamState(NamedTuple):
    """What a detector keeps of a stream's earlier scans, for one model and scan layout."""

    model: LoadedModel
    key: StreamKey
    memory: torch.Tensor | None  # the runner's state: DR-SPAAM's memory
    views: tuple[np.ndarray, ...]  # network-view ranges (N,) of the last T - 1 scans, oldest first


def advanced(state: StreamState, memory: torch.Tensor | None, view: np.ndarray) -> StreamState:
    """``state`` after one more scan, its view (N,) and the runner's new memory: the last
    T - 1 views stay where the model takes T scans a call."""
    earlier = state.model.scans_per_call - 1
    views = (*state.views, view)[-earlier:] if earlier > 0 else ()
    return state._replace(memory=memory, views=views)


def history_to_replay(model: LoadedModel, frame: Frame) -> list[Scan] | None:
    """The scans of ``frame``'s history that ``model`` sees before the frame's own, oldest
    first (the newest T - 1: what it was trained on); None when the frame has no history or
    the model sees one scan only, whose outputs a history cannot change."""
    if frame.history is None or not model.sees_earlier_scans:
        return None
    earlier = model.num_scans - 1
    return [] if earlier == 0 else frame.history.newest(earlier).scans(frame.scan)


def scan_detections(out: BeamOutputs, stamp_ns: int, min_dist: float) -> ScanDetections:
    """People in one scan's outputs: NMS, then back to the scan's beam order and frame."""
    xy_net, scores, mask = postprocess(out.ranges, out.phi, out.prob, out.reg, min_dist)
    if out.beam_order == "cw":
        mask = mask[::-1].copy()
    return ScanDetections(
        stamp_ns=stamp_ns,
        xy=to_scan_frame(np.asarray(xy_net), out.beam_order, out.offset),
        scores=np.asarray(scores, dtype=np.float32),
        instance_mask=mask,
        model_version=out.version,
    )


class Detector:
    """Stateful per sensor stream: feed it the scans of one LiDAR in order (or keyframes
    that carry their history, ``frame_outputs``)."""

    def __init__(
        self,
        model: LoadedModel,
        *,
        expected: ScanGeometry | None = None,
        min_dist: float = 0.5,
        device: str | torch.device = "cpu",
    ) -> None:
        self._model = model
        self._expected = expected
        self._min_dist = min_dist
        self._device = torch.device(device)
        self._stream: StreamState | None = None

    @property
    def model(self) -> LoadedModel:
        return self._model

    def swap(self, model: LoadedModel) -> None:
        """Use ``model`` from the next scan on: one reference assignment, no pause."""
        self._model = model

    def reset(self) -> None:
        """Forget the earlier scans (DR-SPAAM's memory, a multi-scan model's last scans),
        e.g. after a gap in the scan stream."""
        self._stream = None

    def __call__(self, scan: Scan) -> ScanDetections:
        return scan_detections(self.outputs(scan), scan.stamp_ns, self._min_dist)

    def detect_frame(self, frame: Frame) -> ScanDetections:
        """The people in a frame's scan, seen after its history (``frame_outputs``)."""
        return scan_detections(self.frame_outputs(frame), frame.scan.stamp_ns, self._min_dist)

    def outputs(self, scan: Scan) -> BeamOutputs:
        """The network's per-beam outputs for ``scan``, before NMS (what a teacher gives a
        student to learn from); advances what is kept of the stream as a detection does."""
        return self._step(self._model, scan)  # read once: a swap takes effect at the next scan

    def frame_outputs(self, frame: Frame) -> BeamOutputs:
        """``outputs`` of a frame's scan as a detector fed every scan at the LiDAR's rate
        sees it. Where the frame carries a history (a keyframe) and the model sees earlier
        scans (DR-SPAAM, DROW3 over T > 1), the stream starts over on the history's newest
        T - 1 scans: DR-SPAAM runs on each, a stateless model keeps their views. Otherwise
        just ``outputs``, after the frames fed before."""
        model = self._model  # read once, as in ``outputs``
        history = history_to_replay(model, frame)
        if history is not None:
            self.reset()
            for scan in history:
                if model.recurrent:
                    self._step(model, scan)
                else:
                    self._keep_view(model, scan)
        return self._step(model, frame.scan)

    def _step(self, model: LoadedModel, scan: Scan) -> BeamOutputs:
        key = self._checked_key(model, scan)
        p = model.cutout
        ranges, phi, offset = network_view(scan, model.beam_order, p.padding_val)
        state = self._kept(model, key)
        count = model.scans_per_call
        scans = ranges if count == 1 else stacked_views((*state.views, ranges), count)
        x = model_input(scans, phi, p, model.network_input, self._device)
        with torch.inference_mode():
            prob, reg, memory = model.runner(x, state.memory)
        self._stream = advanced(state, memory, ranges)
        return BeamOutputs(
            ranges=ranges,
            phi=phi,
            offset=offset,
            prob=prob.float().cpu().numpy(),
            reg=reg.float().cpu().numpy(),
            beam_order=model.beam_order,
            version=model.version,
        )

    def _keep_view(self, model: LoadedModel, scan: Scan) -> None:
        """Keep a scan's view for a stateless multi-scan model's next calls, run nothing."""
        key = self._checked_key(model, scan)
        ranges, _, _ = network_view(scan, model.beam_order, model.cutout.padding_val)
        self._stream = advanced(self._kept(model, key), None, ranges)

    def _checked_key(self, model: LoadedModel, scan: Scan) -> StreamKey:
        check_scan(scan, self._expected)
        key = StreamKey.of(scan)
        if model.panoramic_only and not key.is_full_circle:
            raise ScanError(
                f"model {model.version} attends across the 0/360 seam and needs a 360-degree "
                f"scan; got {key.beams} beams over "
                f"{math.degrees(key.beams * key.angle_increment):.1f} degrees"
            )
        return key

    def _kept(self, model: LoadedModel, key: StreamKey) -> StreamState:
        """What was kept of this model's stream of scans of this layout, else nothing."""
        state = self._stream
        if state is None or state.model is not model or state.key != key:
            # What other weights or another sensor layout saw means nothing.
            return StreamState(model, key, None, ())
        return state


def eager_runner(network: torch.nn.Module) -> Runner:
    """The plain fp32 path: DROW3 on one scan's cutouts (N, L) or T scans' (N, T, L);
    DR-SPAAM stepping its memory; the student on the scan in polar form (2, N)."""
    network.eval()

    def run(
        x: torch.Tensor, state: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        if isinstance(network, DRSPAAM):
            out = network.step(x.unsqueeze(0), state)  # (1, N, L)
            return out.cls_logits[0, :, 0].sigmoid(), out.reg[0], out.memory
        if isinstance(network, Student):
            batch = x.unsqueeze(0)  # (1, 2, N)
        else:
            batch = x[None] if x.dim() == 3 else x[None, :, None, :]  # (1, N, T, L)
        res = network(batch)
        return res.cls_logits[0, :, 0].sigmoid(), res.reg[0], None

    return run


def loaded_model(
    network: torch.nn.Module, manifest: Manifest, *, version: str, runner: Runner | None = None
) -> LoadedModel:
    """A LoadedModel fed as its manifest says; the plain fp32 runner unless one is given."""
    arch = manifest.arch.root
    if manifest.arch.network_input == "polar" and manifest.num_scans != 1:
        raise ValueError(
            f"a network over the polar scan takes one scan, the manifest says num_scans "
            f"{manifest.num_scans}"
        )
    return LoadedModel(
        runner=runner if runner is not None else eager_runner(network),
        cutout=manifest.cutout,
        beam_order=manifest.beam_order,
        version=version,
        panoramic_only=isinstance(arch, DRSPAAMParams) and arch.panoramic_scan,
        network_input=manifest.arch.network_input,
        num_scans=manifest.num_scans,
        recurrent=isinstance(arch, DRSPAAMParams),
    )


# "onnx": the network under ONNX Runtime on the CPU (common/perception/onnx_backend.py);
# "onnx-int8": its int8 file (common/perception/int8.py).
Precision = Literal["auto", "fp32", "bf16", "eager", "onnx", "onnx-int8"]
ONNX_PRECISIONS = ("onnx", "onnx-int8")


def inference_dtype(
    precision: Precision, device: torch.device, cpu: CpuFeatures | None = None
) -> torch.dtype | None:
    """The fast path's dtype; None means the plain eager fp32 network (or ONNX Runtime's).

    ``auto`` is bf16 on CUDA and on a CPU with native bf16 (``cpu``, detected when not
    given), fp32 elsewhere: emulated bf16 is several times slower than fp32.
    """
    if precision == "eager" or precision in ONNX_PRECISIONS:
        return None
    if precision == "fp32":
        return torch.float32
    if precision == "bf16":
        return torch.bfloat16
    if device.type == "cuda":
        return torch.bfloat16
    native = (cpu if cpu is not None else cpu_features()).native_bf16
    return torch.bfloat16 if native else torch.float32


def fast_runner(network: torch.nn.Module, dtype: torch.dtype) -> Runner:
    """The fast path (common/perception/models/fast.py; student_fast.py) as a Runner: DROW3
    takes one scan's cutouts (N, L) or T scans' (N, T, L), DR-SPAAM one scan's."""
    if isinstance(network, Student):
        student = FastStudent(network.eval(), dtype)

        def run_student(
            polar: torch.Tensor, state: torch.Tensor | None
        ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
            out = student.step(polar)
            return out.cls_prob, out.reg, None

        return run_student
    if not isinstance(network, DROW3 | DRSPAAM):
        raise TypeError(f"no fast path for {type(network).__name__}")
    fast = compile_for_inference(network.eval(), dtype)

    def run(
        cutouts: torch.Tensor, state: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        out = fast.step(cutouts, state)
        return out.cls_prob, out.reg, out.memory

    return run


def load_model(
    directory: Path | str,
    *,
    version: str | None = None,
    expected_sha256: str | None = None,
    precision: Precision = "auto",
    device: str | torch.device = "cpu",
) -> LoadedModel:
    """Load a weights directory (verified, see ``common.perception.weights``) ready to run.

    ``auto`` takes the fast bf16 path where the CPU has native bf16 (``common.machine``) or
    on CUDA, the fast fp32 path otherwise; ``eager`` is the plain network, the reference
    for correctness; ``onnx`` runs the directory's ``model.onnx`` (checked against these
    weights, ``common.perception.onnx_backend``) or, without one, these weights exported;
    ``onnx-int8`` its ``model.int8.onnx`` (``common.perception.int8``), which must exist.
    """
    network, manifest = load_weights(directory, expected_sha256=expected_sha256)
    if precision in ONNX_PRECISIONS:
        check_onnx_path(network, manifest.num_scans)  # before naming files it cannot use
    onnx_model = None
    if precision == "onnx-int8":
        onnx_model = read_int8(directory, manifest)
    elif precision == "onnx" and has_onnx(directory):
        onnx_model = read_onnx(directory, manifest)
    return prepare_model(
        network,
        manifest,
        version=version,
        precision=precision,
        device=device,
        onnx_model=onnx_model,
    )


def prepare_model(
    network: torch.nn.Module,
    manifest: Manifest,
    *,
    version: str | None = None,
    precision: Precision = "auto",
    device: str | torch.device = "cpu",
    onnx_model: bytes | None = None,
) -> LoadedModel:
    """A verified network (``common.perception.weights``) on ``device``, on the path
    ``precision`` picks; ``onnx`` runs ``onnx_model``, or the network exported when None;
    ``onnx-int8`` runs ``onnx_model``, the network's int8 file (``read_int8``)."""
    dev = torch.device(device)
    network = network.to(dev).eval()
    runner: Runner | None
    if precision in ONNX_PRECISIONS:
        runner = onnx_runner(network, dev, onnx_model, manifest, int8=precision == "onnx-int8")
    else:
        dtype = inference_dtype(precision, dev)
        runner = None if dtype is None else fast_runner(network, dtype)
    return loaded_model(network, manifest, version=version or manifest.sha256[:12], runner=runner)


def onnx_runner(
    network: torch.nn.Module,
    device: torch.device,
    model: bytes | None,
    manifest: Manifest,
    *,
    int8: bool = False,
) -> Runner:
    """ONNX Runtime's CPU session of ``model`` (or of ``network`` exported; never for
    ``int8``, whose file is calibrated on scans) as a Runner."""
    if device.type != "cpu":
        raise ValueError(f"precision onnx runs on the CPU, not {device}")
    if not isinstance(network, DROW3 | DRSPAAM | Student):
        raise TypeError(f"no ONNX path for {type(network).__name__}")
    net: Network = network
    check_onnx_path(net, manifest.num_scans)  # a file of the weights alone may predate T > 1
    if int8 and model is None:
        raise OnnxError(
            "precision onnx-int8 needs the model's int8 file (a weights directory quantised "
            f"with `{INT8_REMEDY}`); weights alone cannot be calibrated here"
        )
    cutout_points = manifest.cutout.num_cutout_pts
    return onnx_step(model if model is not None else export_onnx(net, cutout_points))
