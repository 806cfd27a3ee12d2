"""``rangeteach models list|show|rollback|pin|unpin|promote|halt``: the operator's registry client.

Each action is one Zenoh query on ``rt/models/{channel}/registry``
(``common.wire.registry_client``), answered by the trainer that serves the channel with the
channel's whole state or a clear error. A rollback or pin is a new audited activation on
the trainer; the edges follow its announcement. ``promote`` and ``halt`` end a staged
rollout before its canary robots' health does: its version becomes active for all, or its
canaries go back to the active version. Every action but ``list`` and ``show`` is signed
with the operator's key (``--key``; ``rangeteach models new-key`` makes one), whose public
half the trainer must list in ``operator_keys``: the audit log names that key.

    rangeteach models new-key alice --dir ~/.rangeteach
    rangeteach models list --channel site-a --connect tcp/10.0.0.1:7447
    rangeteach models rollback --channel site-a --version 3 --key ~/.rangeteach/alice.key \
        --reason "misses kids"
    rangeteach models halt --channel site-a --key ~/.rangeteach/alice.key --reason "r7 bumps"

``rangeteach status --connect tcp/10.0.0.1:7447`` asks every live edge and trainer on
``rt/status/**`` (every replier's answer) and prints the fleet as a table.
"""

from __future__ import annotations

import argparse
import json
import sys
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import orjson
import zenoh

from common.atomicfile import write_new
from common.wire import keys
from common.wire.acl import PARTY_RULES, Party, access_control
from common.wire.bus import TlsSettings, ZenohSettings, open_session, router_config
from common.wire.control import sign_request
from common.wire.messages import (
    MUTATIONS,
    AuditEntry,
    MessageError,
    RegistryReply,
    RegistryRequest,
    RolloutSummary,
    ServiceStatus,
    VersionSummary,
)
from common.wire.pki import CA_CERT, ROLES, init_ca, issue, party_files
from common.wire.registry_client import RegistryQueryError, query_registry
from common.wire.signing import load_private_key, write_keypair

ACTIONS = ("list", "show", "rollback", "pin", "unpin", "promote", "halt")
SHOWN_METRICS = ("AP0.5", "pseudo_AP0.5")
AUDIT_SHOWN = 10


def zenoh_settings(connect: str | None, config_file: Path | None) -> ZenohSettings:
    """A client session to ``connect`` (no scouting), or the given Zenoh file."""
    if connect is not None:
        return ZenohSettings(
            mode="client", connect=(connect,), multicast_scouting=False, gossip_scouting=False
        )
    return ZenohSettings(config_file=config_file)


# ---------------------------------------------------------------- output


def format_reply(reply: RegistryReply, action: str, shown: int | None = None) -> str:
    """The channel as a table of versions, its staged rollout, its pins and its latest
    audit entries; for ``show``, the robots that refused the version shown."""
    served_by = "" if reply.trainer is None else f" (trainer {reply.trainer})"
    lines = [
        f"channel {reply.channel}: active version {reply.active}{served_by}",
        "",
        f"  {'version':>7} {'':1} {'parent':>6}  {'created (UTC)':<19} {'metric':<13} "
        f"{'value':>6} {'frames':>7}  {'robots':<20} sha256",
    ]
    lines += [_version_row(v) for v in reply.versions]
    if reply.staged is not None:
        lines += ["", *_staged_lines(reply.staged)]
    if reply.pins:
        pins = ", ".join(f"{robot} -> {version}" for robot, version in sorted(reply.pins.items()))
        lines += ["", f"pins: {pins}"]
    if reply.audit and action != "show":
        lines += ["", "audit (newest last):"]
        lines += [_audit_row(e) for e in reply.audit[-AUDIT_SHOWN:]]
    refusals = [e for e in reply.audit or () if e.action == "refused" and e.to_version == shown]
    if action == "show" and refusals:
        lines += ["", "refused by robots (their own reports):"]
        lines += [_audit_row(e) for e in refusals]
    if reply.manifest is not None:
        lines += ["", "manifest:", json.dumps(reply.manifest, indent=2)]
    if reply.note:
        lines += ["", f"note: {reply.note}"]
    return "\n".join(lines)


def _version_row(v: VersionSummary) -> str:
    metric = next((m for m in SHOWN_METRICS if m in v.metrics), "")
    value = f"{v.metrics[metric]:.3f}" if metric else "-"
    window = v.data_window
    robots = window.get("robots")
    robots = ",".join(str(r) for r in robots) if isinstance(robots, list) and robots else "-"
    created = v.created_at.astimezone(UTC).strftime("%Y-%m-%d %H:%M:%S")
    parent = "-" if v.parent is None else str(v.parent)
    return (
        f"  {v.version:>7} {'*' if v.active else '':1} {parent:>6}  {created:<19} "
        f"{metric or '-':<13} {value:>6} {window.get('frames', 0)!s:>7}  {robots[:20]:<20} "
        f"{v.sha256[:12]}"
    )


def _staged_lines(staged: RolloutSummary) -> list[str]:
    """A staged rollout: its canaries, how far it is from promotion, and its failures."""
    since = _when(staged.since_ns)
    running = ", ".join(staged.running) or "none"
    lines = [
        f"staged: version {staged.version} on canaries {', '.join(staged.robots)} since {since}",
        f"  {staged.healthy_robot_minutes:.1f} of {staged.needed_robot_minutes:g} healthy "
        f"robot-minutes (running it now: {running}); {len(staged.failures)} of "
        f"{len(staged.robots)} failed (halt at {staged.halt_failures})",
    ]
    lines += [f"  {robot} failed: {why}" for robot, why in staged.failures.items()]
    return lines


def _when(stamp_ns: int) -> str:
    return datetime.fromtimestamp(stamp_ns / 1e9, UTC).strftime("%Y-%m-%d %H:%M:%S")


def _audit_row(e: AuditEntry) -> str:
    when = _when(e.stamp_ns)
    if e.action == "refused":  # a robot's report, not an activation: no number of its own
        return f"  {when} {e.robot} refused version {e.to_version} (by {e.by}): {e.reason}"
    target = f" for {e.robot}" if e.robot else ""
    robots = ", ".join(e.robots)
    on = (
        f" on canaries {robots}"
        if e.action == "stage"
        else f" (failed on {robots})"
        if robots
        else ""
    )
    why = f": {e.reason}" if e.reason else ""
    return (
        f"  #{e.activation} {when} {e.action}{target} {e.from_version} -> {e.to_version}{on} "
        f"by {e.by}{why}"
    )


# ---------------------------------------------------------------- command line


def register_registry_actions(actions: Any) -> None:
    """Add the registry actions to ``rangeteach models``' actions."""
    for action in ACTIONS:
        parser: argparse.ArgumentParser = actions.add_parser(
            action, help=f"{action} on a channel's registry (a Zenoh query to its trainer)"
        )
        parser.add_argument("--channel", required=True, help="the model channel")
        parser.add_argument(
            "--version",
            type=int,
            required=action in ("show", "rollback", "pin"),
            help="promote, halt: only if this is the staged version",
        )
        parser.add_argument("--robot", required=action in ("pin", "unpin"))
        if action in MUTATIONS:
            parser.add_argument(
                "--key",
                type=Path,
                required=True,
                help="your Ed25519 private key (PEM): it signs the request, the audit names it",
            )
        parser.add_argument("--reason", default="", help="why (goes to the audit log)")
        where = parser.add_mutually_exclusive_group()
        where.add_argument("--connect", metavar="ENDPOINT", help="e.g. tcp/10.0.0.1:7447")
        where.add_argument("--zenoh-config", type=Path, help="Zenoh JSON5 file")
        parser.add_argument("--timeout", type=float, default=5.0, help="seconds to wait")
        parser.add_argument("--json", action="store_true", help="print the reply as JSON")
        parser.set_defaults(run=_run, registry_op=action)
    keygen = actions.add_parser("new-key", help="write an operator key pair NAME.key, NAME.pub")
    keygen.add_argument("name", help="the operator's name: the trainer's audit log shows it")
    keygen.add_argument("--dir", type=Path, required=True, help="where to write the pair")
    keygen.set_defaults(run=_new_key)


def _new_key(args: argparse.Namespace) -> int:
    private, public = write_keypair(args.dir, args.name)
    print(
        f"wrote {private} (keep it private) and {public} (list it in the trainer's operator_keys)"
    )
    return 0


def _run(args: argparse.Namespace) -> int:
    try:
        request = RegistryRequest(
            op=args.registry_op, version=args.version, robot=args.robot, reason=args.reason
        )
    except ValueError as err:
        raise RegistryQueryError(f"bad request: {err}") from err
    if request.mutates:
        request = sign_request(request, args.channel, load_private_key(args.key))
    try:
        session = open_session(zenoh_settings(args.connect, args.zenoh_config))
    except zenoh.ZError as err:
        raise ConnectionError(f"cannot join zenoh: {err}") from err
    with session:
        reply = query_registry(session, args.channel, request, args.timeout)
    if args.json:
        print(orjson.dumps(orjson.loads(reply.encode()), option=orjson.OPT_INDENT_2).decode())
    else:
        print(format_reply(reply, args.registry_op, args.version))
    return 0


# ---------------------------------------------------------------- status

ROLE_ORDER = {"trainer": 0, "edge": 1}
# What a row shows of each role: (rate counter, its unit, acked, queue waiting).
ROW_COUNTERS = {
    "edge": ("scans_detected", "scans/s", "keyframes_acked", "outbox_pending"),
    "trainer": ("frames_spooled", "frames/s", "frames_acked", "inbox_frames"),
}


def query_status(session: zenoh.Session, timeout_s: float) -> tuple[list[ServiceStatus], list[str]]:
    """Every live service's status (every replier's: no consolidation) and what could not
    be read. A reply counts only if its key names the service its body claims to be."""
    statuses: list[ServiceStatus] = []
    unreadable: list[str] = []
    replies = session.get(
        keys.ALL_STATUS,
        target=zenoh.QueryTarget.ALL,
        consolidation=zenoh.ConsolidationMode.NONE,
        timeout=timeout_s,
    )
    for reply in replies:
        sample = reply.ok
        if sample is None:
            unreadable.append("an error reply")
            continue
        key = str(sample.key_expr)
        try:
            role, name = keys.service_of_status(key)
            status = ServiceStatus.decode(sample.payload.to_bytes())
            if (status.role, status.name) != (role, name):
                raise MessageError(f"claims to be {status.role} {status.name}")
        except (ValueError, MessageError) as err:
            unreadable.append(f"{_printable(key)}: {_printable(str(err))}")
            continue
        statuses.append(status)
    return statuses, unreadable


def format_status(statuses: list[ServiceStatus]) -> str:
    """The fleet as a table, trainers first, and each unhealthy service's problems."""
    ordered = sorted(statuses, key=lambda s: (ROLE_ORDER[s.role], s.name))
    header = (
        f"{'role':<8} {'name':<20} {'health':<7} {'uptime':>9}  {'versions':<24} "
        f"{'rate':>16} {'acked':>7} {'queue':>6} {'drops':>6} {'refusals':>8}"
    )
    lines = [header]
    for s in ordered:
        rate_key, unit, acked, queue = ROW_COUNTERS[s.role]
        c = s.counters
        rate = c.get(rate_key, 0.0) / s.uptime_s if s.uptime_s > 0 else 0.0
        versions = ", ".join(
            f"{channel}:{'-' if v is None else v}" for channel, v in sorted(s.versions.items())
        )
        lines.append(
            f"{s.role:<8} {s.name:<20} {'ok' if s.healthy else 'FAIL':<7} "
            f"{_duration(s.uptime_s):>9}  {versions[:24]:<24} {f'{rate:.2f} {unit}':>16} "
            f"{_count(c.get(acked)):>7} {_count(c.get(queue)):>6} {_count(c.get('drops')):>6} "
            f"{_count(c.get('refusals')):>8}"
        )
    for s in ordered:
        lines += [f"{s.role} {s.name}: {_printable(p)}" for p in s.problems]
    return "\n".join(lines)


def _duration(seconds: float) -> str:
    whole = int(seconds)
    hours, rest = divmod(whole, 3600)
    return f"{hours}:{rest // 60:02d}:{rest % 60:02d}"


def _count(value: float | None) -> str:
    return "-" if value is None else f"{value:.0f}"


def _printable(text: str) -> str:
    """``text`` without control characters: a reply must not drive the terminal."""
    return "".join(ch if ch.isprintable() else "?" for ch in text)


def register_status(subparsers: Any) -> None:
    """``rangeteach status``: every live service's stats over Zenoh, as a table."""
    parser: argparse.ArgumentParser = subparsers.add_parser(
        "status", help="ask every live edge and trainer for its status (a Zenoh query)"
    )
    where = parser.add_mutually_exclusive_group()
    where.add_argument("--connect", metavar="ENDPOINT", help="e.g. tcp/10.0.0.1:7447")
    where.add_argument("--zenoh-config", type=Path, help="Zenoh JSON5 file")
    parser.add_argument("--timeout", type=float, default=3.0, help="seconds to wait for replies")
    parser.add_argument("--json", action="store_true", help="print the replies as JSON")
    parser.set_defaults(run=_status)


def _status(args: argparse.Namespace) -> int:
    try:
        session = open_session(zenoh_settings(args.connect, args.zenoh_config))
    except zenoh.ZError as err:
        raise ConnectionError(f"cannot join zenoh: {err}") from err
    with session:
        statuses, unreadable = query_status(session, args.timeout)
    for problem in unreadable:
        print(f"unreadable status reply: {problem}", file=sys.stderr)
    if not statuses:
        print(
            f"no service answered on {keys.ALL_STATUS} within {args.timeout:g} s", file=sys.stderr
        )
        return 1
    if args.json:
        replies = [orjson.loads(s.encode()) for s in statuses]
        print(orjson.dumps(replies, option=orjson.OPT_INDENT_2).decode())
    else:
        print(format_status(statuses))
    return 0


# ---------------------------------------------------------------- pki


def register_pki(subparsers: Any) -> None:
    """``rangeteach pki init|issue|router-config``: a site's certificates and its router."""
    parser: argparse.ArgumentParser = subparsers.add_parser(
        "pki", help="a site's CA, certificates for mutual TLS, and its router's config"
    )
    actions = parser.add_subparsers(dest="pki_command", required=True, metavar="ACTION")
    init = actions.add_parser("init", help="write the site's CA: DIR/ca.pem, DIR/ca.key (0600)")
    init.add_argument("--dir", type=Path, required=True)
    init.add_argument("--site", required=True, help="the site's name, in the CA's")
    init.set_defaults(run=_pki_init)
    issue_ = actions.add_parser(
        "issue", help="a party's certificate and key, common name ROLE.NAME, signed by the CA"
    )
    issue_.add_argument("--dir", type=Path, required=True, help="the CA's directory")
    issue_.add_argument("role", choices=ROLES)
    issue_.add_argument("name", help="the robot's, trainer's (its `name`), operator's or router's")
    issue_.add_argument(
        "--host", nargs="+", default=(), help="DNS names or IPs it listens on (routers)"
    )
    issue_.add_argument("--out", type=Path, help="where to write (default: the CA's directory)")
    issue_.set_defaults(run=_pki_issue)
    router = actions.add_parser(
        "router-config", help="a router's Zenoh config: mutual TLS and the fleet's access control"
    )
    router.add_argument("--dir", type=Path, required=True, help="holds ca.pem and the router's")
    router.add_argument("--name", required=True, help="the router's certificate name")
    router.add_argument("--listen", nargs="+", required=True, help="e.g. tls/0.0.0.0:7447")
    for role in ("robots", "trainers", "operators"):
        router.add_argument(
            f"--{role}", nargs="*", default=(), help=f"the {role} that connect to this router"
        )
    router.add_argument(
        "--connect", nargs="+", default=(), help="routers to link to, e.g. tls/cloud:7447"
    )
    router.add_argument(
        "--via",
        action="append",
        type=via_party,
        default=[],
        metavar="ROUTER=ROLE.NAME,...",
        help="another router's link and the parties it speaks for (repeat): on a site router "
        "the cloud router's trainers and operators, on the cloud router a site's robots",
    )
    router.add_argument("--out", type=Path, required=True, help="the JSON5 file for zenohd -c")
    router.set_defaults(run=_pki_router_config)


def _pki_init(args: argparse.Namespace) -> int:
    certificate = init_ca(args.dir, args.site)
    print(f"wrote {certificate} (give it to every party) and its key (keep it offline)")
    return 0


def _pki_issue(args: argparse.Namespace) -> int:
    certificate, key = issue(args.dir, args.role, args.name, hosts=args.host, out=args.out)
    print(f"wrote {certificate} and {key} (for {args.role} {args.name} only)")
    return 0


def via_party(text: str) -> tuple[str, list[Party]]:
    """``cloud=trainer.gpu0,operator.al`` -> ("cloud", [("trainer", "gpu0"), ...])."""
    router, sep, listed = text.partition("=")
    if not sep or not router or not listed:
        raise argparse.ArgumentTypeError(f"{text!r}: use ROUTER=ROLE.NAME[,ROLE.NAME...]")
    parties: list[Party] = []
    for item in listed.split(","):
        role, dot, name = item.strip().partition(".")
        if not dot or role not in PARTY_RULES or not name:
            raise argparse.ArgumentTypeError(
                f"{item!r}: a party is robot.NAME, trainer.NAME or operator.NAME"
            )
        parties.append((role, name))  # type: ignore[arg-type]  # checked just above
    return router, parties


def _pki_router_config(args: argparse.Namespace) -> int:
    certificate, key = party_files(args.dir, "router", args.name)
    tls = TlsSettings(root_ca=args.dir / CA_CERT, certificate=certificate, private_key=key)
    rules = access_control(args.robots, args.trainers, args.operators, dict(args.via))
    config = router_config(args.listen, tls, rules, connect=args.connect)
    write_new(args.out, json.dumps(config, indent=2).encode() + b"\n", 0o644)
    print(f"wrote {args.out}: zenohd -c {args.out}")
    return 0
