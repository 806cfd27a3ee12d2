"""A router's access control for a fleet: who may put, subscribe, query and serve what.

Zenoh's ``access_control`` (deny by default) grants by the certificate's common name
(``common.wire.pki``: ``robot.r7``, ``trainer.gpu0``, ``operator.alice``), so a party is who
its certificate says and nothing it writes on the wire can widen that. ``access_control``
builds the rules from the fleet's names, one set per party, with every key expression from
``common.wire.keys``:

- a **robot** puts only under its own ``rt/robots/{robot}/**`` and its own liveliness
  token, and subscribes and queries only the channels' announcements and weights (and its
  own acks), so it can neither speak for another robot nor serve or announce a model;
- a **trainer** serves ``rt/models/**`` (announcements, weights, registry, progress), puts
  acks to the robots and subscribes to their frames, events and liveliness;
- an **operator** queries and watches ``rt/models/**`` and the robots' events, and serves
  and puts nothing;
- each robot and trainer answers ``rangeteach status`` on its own ``rt/status/...`` key
  only, and only operators ask ``rt/status/**``.

"Ingress" is what a party sends the router, "egress" what the router passes on to it (a
robot receives announcements, acks and replies; the declarations it needs to know whom it
talks to). A robot's ROS 2 topics stay on the robot: this router carries rangeteach's keys
only.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import Any

from common.wire import keys
from common.wire.pki import Role, common_name

_PUT = ["put", "delete"]


def _rule(
    rule_id: str, messages: Sequence[str], flow: str, key_exprs: Iterable[str]
) -> dict[str, Any]:
    return {
        "id": rule_id,
        "messages": list(messages),
        "flows": [flow],
        "permission": "allow",
        "key_exprs": sorted(set(key_exprs)),
    }


def robot_rules(robot: str) -> list[dict[str, Any]]:
    own = keys.robot_subtree(robot)
    models = [keys.ALL_ANNOUNCES, keys.ALL_WEIGHTS]
    trainers = [keys.ALL_ALIVE_TRAINERS]
    p = f"robot-{robot}"
    return [
        _rule(f"{p}-puts", _PUT, "ingress", [own]),
        _rule(f"{p}-token", ["liveliness_token"], "ingress", [keys.alive_robot(robot)]),
        _rule(f"{p}-listens", ["declare_subscriber"], "ingress", [*models, keys.robot_acks(robot)]),
        _rule(f"{p}-asks", ["query"], "ingress", models),
        _rule(
            f"{p}-watches",
            ["declare_liveliness_subscriber", "liveliness_query"],
            "ingress",
            trainers,
        ),
        _rule(f"{p}-hears", ["put"], "egress", [keys.ALL_ANNOUNCES, keys.robot_acks(robot)]),
        _rule(f"{p}-answered", ["reply"], "egress", models),
        _rule(f"{p}-sees", ["liveliness_token"], "egress", trainers),
        _rule(f"{p}-readers", ["declare_subscriber"], "egress", [own]),
        _rule(f"{p}-servers", ["declare_queryable"], "egress", models),
        *_status_rules(p, keys.status_robot(robot)),
    ]


def _status_rules(p: str, own_status: str) -> list[dict[str, Any]]:
    """A service answers status queries on its own status key. It is passed the queries of
    all of ``rt/status/**``: a query of ``rangeteach status`` is of the whole subtree, and a
    rule grants only what its key expression includes."""
    return [
        _rule(f"{p}-status", ["declare_queryable", "reply"], "ingress", [own_status]),
        _rule(f"{p}-status-asked", ["query"], "egress", [keys.ALL_STATUS]),
    ]


def trainer_rules(trainer: str) -> list[dict[str, Any]]:
    models = [keys.ALL_MODELS]
    robots = [keys.ALL_ROBOTS]
    alive = [keys.ALL_ALIVE]
    sim = [keys.ALL_SIM]
    p = f"trainer-{trainer}"
    return [
        _rule(f"{p}-puts", _PUT, "ingress", [*models, keys.ALL_ACKS]),
        _rule(f"{p}-serves", ["declare_queryable", "reply"], "ingress", models),
        _rule(f"{p}-listens", ["declare_subscriber"], "ingress", [*robots, *sim]),
        _rule(f"{p}-token", ["liveliness_token"], "ingress", [keys.alive_trainer(trainer)]),
        _rule(
            f"{p}-watches",
            ["declare_liveliness_subscriber", "liveliness_query"],
            "ingress",
            alive,
        ),
        _rule(f"{p}-hears", ["put"], "egress", [*robots, *sim]),
        _rule(f"{p}-asked", ["query"], "egress", models),
        _rule(f"{p}-sees", ["liveliness_token"], "egress", alive),
        _rule(f"{p}-readers", ["declare_subscriber"], "egress", [*models, keys.ALL_ACKS]),
        *_status_rules(p, keys.status_trainer(trainer)),
    ]


def operator_rules(operator: str) -> list[dict[str, Any]]:
    models = [keys.ALL_MODELS]
    asked = [*models, keys.ALL_STATUS]
    watched = [*models, keys.ALL_EVENTS]
    alive = [keys.ALL_ALIVE]
    p = f"operator-{operator}"
    return [
        _rule(f"{p}-asks", ["query"], "ingress", asked),
        _rule(f"{p}-listens", ["declare_subscriber"], "ingress", watched),
        _rule(
            f"{p}-watches",
            ["declare_liveliness_subscriber", "liveliness_query"],
            "ingress",
            alive,
        ),
        _rule(f"{p}-answered", ["reply"], "egress", asked),
        _rule(f"{p}-hears", ["put"], "egress", watched),
        _rule(f"{p}-sees", ["liveliness_token"], "egress", alive),
        _rule(f"{p}-servers", ["declare_queryable"], "egress", asked),
    ]


def access_control(
    robots: Sequence[str], trainers: Sequence[str], operators: Sequence[str]
) -> dict[str, Any]:
    """Zenoh's ``access_control`` section for a router of this fleet (deny by default)."""
    parties: list[tuple[Role, str, list[dict[str, Any]]]] = [
        *(("robot", r, robot_rules(r)) for r in robots),
        *(("trainer", t, trainer_rules(t)) for t in trainers),
        *(("operator", o, operator_rules(o)) for o in operators),
    ]
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    for role, name, granted in parties:
        subject = f"{role}-{name}"
        rules.extend(granted)
        subjects.append({"id": subject, "cert_common_names": [common_name(role, name)]})
        policies.append({"rules": [r["id"] for r in granted], "subjects": [subject]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }
