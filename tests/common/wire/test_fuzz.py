"""Property-based fuzzing (hypothesis) of every decoder that reads what the network, a disk or
an operator hands in: wire messages, signed envelopes and announcements, registry requests,
manifests, MCAP recordings and configs. The property is the same everywhere: the decoder
answers or raises its own clear error, never anything else.

CI tries ``RANGETEACH_FUZZ_EXAMPLES`` inputs per property (default 200); ``make fuzz`` runs
20000 and prints hypothesis' statistics (inputs tried, and any failure it shrank).
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from collections.abc import Callable
from pathlib import Path

import pytest
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

from common.config import ConfigError, load_config
from common.data.dataset import read_frames
from common.data.frame import Frame
from common.data.mcaplog import DatasetError
from common.data.sensors import Rig
from common.perception.weights import WeightsError, parse_manifest
from common.sim.export import write_sequence
from common.sim.scenarios import preset
from common.sim.simulation import SequenceSimulator, simulate_frames
from common.wire.control import AuthError, TrainerTrust, sign_announce
from common.wire.messages import Announce, MessageError, RegistryRequest
from common.wire.signing import verify_manifest_bytes
from edge.config import EdgeConfig
from tests.common.wire.test_messages import decoders
from tests.edge.tiny_models import tiny_model
from trainer.service_config import TrainerServiceConfig

EXAMPLES = int(os.environ.get("RANGETEACH_FUZZ_EXAMPLES", "200"))
FUZZ = settings(
    max_examples=EXAMPLES,
    deadline=None,  # a shared 2-core machine: time is the benchmarks' business
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
    derandomize=EXAMPLES <= 200,  # CI: the same inputs on every run; make fuzz: new ones
)
KEY = Ed25519PrivateKey.generate()

json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=20),
    lambda children: (
        st.lists(children, max_size=5) | st.dictionaries(st.text(max_size=12), children, max_size=6)
    ),
    max_leaves=30,
)


def _valid() -> dict[str, tuple[Callable[[bytes], object], bytes]]:
    p = preset("jrdb-like")
    rig: Rig = p.rig
    frames: list[Frame] = simulate_frames(p, seed=3, seconds=0.2)
    return decoders(rig, max(frames, key=lambda f: sum(len(b.boxes) for b in f.boxes)))


VALID = _valid()


@st.composite
def mutated(draw: st.DrawFn, valid: bytes) -> bytes:
    """``valid`` cut, with bytes flipped, inserted or overwritten at places hypothesis picks."""
    data = bytearray(valid)
    for _ in range(draw(st.integers(1, 6))):
        kind = draw(st.sampled_from(["flip", "cut", "insert", "overwrite"]))
        at = draw(st.integers(0, max(0, len(data) - 1)))
        if kind == "flip" and data:
            data[at] ^= 1 << draw(st.integers(0, 7))
        elif kind == "cut":
            del data[at:]
        elif kind == "insert":
            data[at:at] = draw(st.binary(max_size=16))
        elif data:
            chunk = draw(st.binary(min_size=1, max_size=8))
            data[at : at + len(chunk)] = chunk
    return bytes(data)


@pytest.mark.parametrize("name", sorted(VALID))
@FUZZ
@given(data=st.data())
def test_every_wire_decoder_raises_only_message_errors(name: str, data: st.DataObject) -> None:
    decode, valid = VALID[name]
    payload = data.draw(st.one_of(st.binary(max_size=512), mutated(valid)))
    with contextlib.suppress(MessageError):
        decode(payload)


@FUZZ
@given(body=json_values)
def test_json_messages_of_any_shape_raise_only_message_errors(body: object) -> None:
    payload = json.dumps(body).encode()  # big integers and NaN too, which orjson refuses
    for name, (decode, _) in VALID.items():
        if name in ("Keyframe", "WeightsBundle", "ScanMsg", "SignedMessage"):
            continue
        with contextlib.suppress(MessageError):
            decode(payload)


@FUZZ
@given(data=st.data())
def test_an_edge_opens_only_signed_announcements(data: st.DataObject) -> None:
    signed = sign_announce(Announce("c", 1, "a" * 64, {}, 1, 0, "t"), KEY).encode()
    trust = TrainerTrust([KEY.public_key()])
    payload = data.draw(st.one_of(st.binary(max_size=512), mutated(signed)))
    try:
        announce, _ = trust.open_announce(payload)
    except (MessageError, AuthError):
        return
    assert payload == signed or announce.channel == "c"  # anything else is a forgery let in


@FUZZ
@given(text=st.text(max_size=300))
def test_registry_requests_of_any_text_raise_only_message_errors(text: str) -> None:
    with contextlib.suppress(MessageError):
        RegistryRequest.from_parameters_text(text)


MANIFEST = tiny_model(1, KEY).manifest


@FUZZ
@given(data=st.data())
def test_manifests_raise_only_weights_errors(data: st.DataObject) -> None:
    payload = data.draw(st.one_of(st.binary(max_size=512), mutated(MANIFEST)))
    for read in (parse_manifest, lambda b: verify_manifest_bytes(b, [KEY.public_key()])):
        with contextlib.suppress(WeightsError):
            read(payload)


@FUZZ
@given(fields=st.dictionaries(st.sampled_from(sorted(EdgeConfig.model_fields)), json_values))
def test_configs_of_any_shape_raise_only_config_errors(fields: dict[str, object]) -> None:
    for model in (EdgeConfig, TrainerServiceConfig):
        with contextlib.suppress(ConfigError, ValidationError):
            load_config(model, cli=fields, environ={})


@FUZZ
@given(text=st.text(max_size=200))
def test_yaml_files_of_any_text_raise_only_config_errors(tmp_path: Path, text: str) -> None:
    path = tmp_path / "edge.yaml"
    path.write_text(text)
    with contextlib.suppress(ConfigError, ValidationError):
        load_config(EdgeConfig, path=path, environ={})


def _small_recording() -> bytes:
    """A real dataset MCAP of a fifth of a second of the simulated budget robot."""
    with tempfile.TemporaryDirectory() as directory:
        path = Path(directory) / "seq.mcap"
        p = preset("budget-robot")
        write_sequence(path, p, list(SequenceSimulator(p, 6, 0).run(0.2)), {})
        return path.read_bytes()


RECORDING = _small_recording()


# Hypothesis would print a failing recording whole: it is tens of kB.
@pytest.mark.filterwarnings("ignore:Generating overly large repr")
@FUZZ
@given(payload=st.one_of(st.binary(max_size=1024), mutated(RECORDING)))
def test_recordings_of_garbage_raise_only_dataset_errors(tmp_path: Path, payload: bytes) -> None:
    path = tmp_path / "fuzzed.mcap"
    path.write_bytes(payload)
    with contextlib.suppress(DatasetError):
        for _ in read_frames(path):
            pass
