"""The units, container recipes and compose file in deploy/ hold together: systemd finds
nothing wrong with the units (where systemd-analyze is installed), and every command,
flag, environment variable and file they name is one the services accept and the
repository has. No container runtime is needed (nor used)."""

from __future__ import annotations

import re
import shlex
import shutil
import subprocess
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import pytest
import yaml
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

from common.config import load_config
from edge import main as edge_main
from edge.config import EdgeConfig
from trainer import service_main
from trainer.service_config import TrainerServiceConfig

REPO = Path(__file__).resolve().parents[1]
DEPLOY = REPO / "deploy"
UNITS = sorted((DEPLOY / "systemd").glob("*.service"))
DOCKERFILES = sorted((DEPLOY / "containers").glob("*.Dockerfile"))
EXPOSURE_LIMIT = 4.0  # systemd-analyze security: 0 (locked down) to 10 (exposed)


def makefile_torch_pin() -> str:
    [pin] = re.findall(r"torch==([0-9.]+)", (REPO / "Makefile").read_text())
    return pin


def unit_root(tmp_path: Path) -> Path:
    """A root for systemd-analyze: the host's system units, the services' executables (empty
    scripts: what is checked is the units, not an install) and ours."""
    root = tmp_path / "root"
    shutil.copytree("/usr/lib/systemd/system", root / "usr/lib/systemd/system", symlinks=True)
    units = root / "etc/systemd/system"
    units.mkdir(parents=True)
    for unit in UNITS:
        shutil.copy(unit, units)
        for word in shlex.split(unit_settings(unit)["ExecStart"][0]):
            if word.startswith("/"):
                executable = root / word.lstrip("/")
                executable.parent.mkdir(parents=True, exist_ok=True)
                executable.write_text("#!/bin/sh\n")
                executable.chmod(0o755)
                break
    return root


def unit_settings(unit: Path) -> dict[str, list[str]]:
    settings: dict[str, list[str]] = {}
    for line in unit.read_text().splitlines():
        if "=" in line and not line.startswith(("#", "[")):
            key, _, value = line.partition("=")
            settings.setdefault(key, []).append(value)
    return settings


def unit_environment(unit: Path) -> dict[str, str]:
    """The unit's ``Environment=`` with systemd's directory specifiers as a system service
    gets them."""
    specifiers = {"%S": "/var/lib", "%C": "/var/cache", "%L": "/var/log", "%d": "/run/creds"}
    environment = {}
    for assignment in unit_settings(unit).get("Environment", []):
        name, _, value = assignment.partition("=")
        for specifier, directory in specifiers.items():
            value = value.replace(specifier, directory)
        environment[name] = value
    return environment


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="no systemd-analyze here")
def test_systemd_finds_nothing_wrong_with_the_units_and_they_are_hardened(tmp_path: Path) -> None:
    assert {u.name for u in UNITS} >= {"rangeteach-edge.service", "rangeteach-trainer.service"}
    root = unit_root(tmp_path)
    names = [u.name for u in UNITS]
    verify = subprocess.run(
        ["systemd-analyze", "verify", "--man=no", f"--root={root}"]
        + [str(root / "etc/systemd/system" / n) for n in names],
        capture_output=True,
        text=True,
    )
    assert verify.returncode == 0 and verify.stderr == "", verify.stderr  # unknown keys warn
    for name in names:
        security = subprocess.run(
            [
                *("systemd-analyze", "security", "--offline=yes", f"--root={root}", "--no-pager"),
                *(f"--threshold={round(10 * EXPOSURE_LIMIT)}", name),
            ],
            capture_output=True,
            text=True,
        )
        assert security.returncode == 0, security.stdout[-2000:] + security.stderr


@pytest.mark.parametrize("unit", [u for u in UNITS if "router" not in u.name], ids=lambda p: p.name)
def test_a_units_command_and_environment_make_a_valid_config(unit: Path) -> None:
    settings = unit_settings(unit)
    assert settings["Restart"] == ["on-failure"]
    assert settings["RestartPreventExitStatus"] == ["2"]  # a bad config: restarts repeat it
    [command] = settings["ExecStart"]
    program, *argv = shlex.split(command)
    argv = [a.replace("/etc/rangeteach/", f"{DEPLOY}/") for a in argv]  # the examples
    environ = unit_environment(unit)
    config = service_config(Path(program).name, argv, environ)
    assert str(config.signing_key).startswith("/run/creds/")  # LoadCredential's copy
    credentials = [c.partition(":")[0] for c in settings["LoadCredential"]]
    assert Path(str(config.signing_key)).name in credentials
    for directory in state_directories(config):
        assert directory.is_absolute() and directory.parts[1:3] in (
            ("var", "lib"),
            ("var", "log"),
        ), directory  # ProtectSystem=strict leaves only the unit's own directories writable


def service_config(
    program: str, argv: list[str], environ: Mapping[str, str]
) -> EdgeConfig | TrainerServiceConfig:
    """The config a service resolves from ``argv`` and ``environ`` (validated)."""
    if program == "edge-agent":
        return edge_main.resolve_config(argv, environ)
    assert program == "trainer-service", program
    args = service_main.parser().parse_args(argv)
    return load_config(
        TrainerServiceConfig,
        path=args.config,
        env_prefix=service_main.ENV_PREFIX,
        cli=service_main.cli_overrides(args),
        environ=environ,
    )


def state_directories(config: EdgeConfig | TrainerServiceConfig) -> list[Path]:
    if isinstance(config, EdgeConfig):
        assert config.log.directory is not None  # the units and images keep a run log
        return [config.cache_dir, config.log.directory]
    return [config.data_dir]


@pytest.mark.parametrize("dockerfile", DOCKERFILES, ids=lambda p: p.name)
def test_a_container_recipe_copies_what_exists_and_pins_torch_as_the_makefile(
    dockerfile: Path,
) -> None:
    text = dockerfile.read_text()
    instructions = [line.split(maxsplit=1) for line in joined_lines(text)]
    copied = [args.split()[0] for op, args in instructions if op == "COPY"]
    assert copied and all((REPO / source).exists() for source in copied), copied
    ignored = (REPO / ".dockerignore").read_text().split()
    assert ".venv" in ignored and ".git" in ignored  # the context stays the sources
    role = "edge" if "edge-agent" in text else "trainer"
    assert f'--no-deps ".[{role},onnx]"' in text  # the role's own extra, nothing more
    assert f"--require-hashes -r deploy/locks/{role}.txt" in text  # what it depends on
    if role == "edge":  # torch from its CPU index, at the Makefile's pin
        assert f"ARG TORCH_VERSION={makefile_torch_pin()}" in text
    [entrypoint] = [args for op, args in instructions if op == "ENTRYPOINT"]
    [program] = yaml.safe_load(entrypoint)
    assert Path(program).name in {"edge-agent", "trainer-service"}
    [cmd] = [args for op, args in instructions if op == "CMD"]
    environ = dict(re.findall(r"(RANGETEACH_\w+)=(\S+)", text))
    with pytest.MonkeyPatch.context() as patch:
        patch.chdir(REPO)  # the image's WORKDIR holds the sources, deploy/ included
        config = service_config(Path(program).name, yaml.safe_load(cmd), environ)
    assert all(d.is_absolute() for d in state_directories(config))  # on the volume


def joined_lines(text: str) -> list[str]:
    """A Dockerfile's instructions, continuation lines joined, comments dropped."""
    out: list[str] = []
    for line in text.splitlines():
        if not line.strip() or line.startswith("#"):
            continue
        if out and out[-1].endswith("\\"):
            out[-1] = out[-1][:-1] + " " + line.strip()
        else:
            out.append(line.strip())
    return out


def test_the_compose_files_services_take_their_commands_and_mounts() -> None:
    compose: dict[str, Any] = yaml.safe_load((DEPLOY / "compose.yaml").read_text())
    services = compose["services"]
    assert set(services) == {"router", "keys", "trainer", "robot"}
    router = (DEPLOY / "zenoh-router.json5").read_text()
    assert '"tcp/0.0.0.0:7447"' in router and 'mode: "router"' in router
    for name in ("trainer", "robot"):
        service = services[name]
        dockerfile = REPO / service["build"]["dockerfile"]
        assert dockerfile in DOCKERFILES
        program = "trainer-service" if name == "trainer" else "edge-agent"
        argv = [a.replace("/var/lib/rangeteach/keys", str(DEPLOY)) for a in service["command"]]
        with pytest.MonkeyPatch.context() as patch:
            patch.chdir(REPO)
            config = service_config(program, argv, service.get("environment", {}))
        assert config.zenoh.connect == ("tcp/router:7447",)
        assert config.zenoh.config_file == Path("deploy/zenoh-client.json5")
        [probe] = [a for a in service["healthcheck"]["test"] if "healthz" in a]
        assert f"http://{config.metrics.listen}/healthz" in probe  # where it serves
    for service in services.values():
        for volume in service.get("volumes", []):
            source = volume.split(":")[0]
            if source.startswith("."):
                assert (DEPLOY / source).is_file(), source


def locked_pins(lock: Path) -> dict[str, tuple[str, str]]:
    """name -> (version, marker) of each package a uv lock file pins, hashes checked."""
    pins: dict[str, tuple[str, str]] = {}
    for block in re.split(r"\n(?=[A-Za-z0-9])", lock.read_text()):
        head = block.split("\\")[0].strip()
        if head.startswith("#") or "==" not in head:
            continue
        assert "--hash=sha256:" in block, head  # pip install --require-hashes takes it
        requirement = Requirement(head)
        [(_, version)] = [(s.operator, s.version) for s in requirement.specifier]
        pins[canonicalize_name(requirement.name)] = (version, str(requirement.marker or ""))
    return pins


def role_requirements(extras: tuple[str, ...]) -> list[Requirement]:
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    wanted = [*project["dependencies"]]
    for extra in extras:
        wanted += project["optional-dependencies"][extra]
    return [Requirement(r) for r in wanted]


@pytest.mark.parametrize("role", ["edge", "trainer"])
def test_a_roles_lock_pins_what_pyproject_asks_and_torch_as_the_makefile(role: str) -> None:
    pins = locked_pins(DEPLOY / "locks" / f"{role}.txt")
    for requirement in role_requirements((role, "onnx")):
        name = canonicalize_name(requirement.name)
        version, marker = pins[name]
        if name == "torch":
            continue
        assert requirement.specifier.contains(version), (name, version, requirement)
        assert marker == "" or "never" not in marker, name
    torch_version, torch_marker = pins["torch"]
    if role == "edge":  # installed from torch's CPU index, outside the lock
        assert torch_marker == 'sys_platform == "never"'
        assert not {"matplotlib", "tqdm", "motmetrics", "pandas"} & set(pins)
    else:
        assert (torch_version, torch_marker) == (makefile_torch_pin(), "")
    assert (DEPLOY / "locks" / "torch.txt").read_text().split()[
        -1
    ] == f"torch=={makefile_torch_pin()}"
