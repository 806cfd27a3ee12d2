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
  acks to the robots, subscribes to their frames, events and liveliness, and declares its
  own liveliness tokens: its name's and one per channel it owns (``trainer.ownership``);
- an **operator** queries and watches ``rt/models/**`` and the robots' events, and serves
  and puts nothing;
- each robot and trainer answers ``rangeteach status`` on its own ``rt/status/...`` key
  only, and only operators ask ``rt/status/**``.

"Ingress" is what a party sends the router, "egress" what the router passes on to it (a
robot receives announcements, acks and replies; the declarations it needs to know whom it
talks to).

Routers in a chain (robots on a site router, the trainers and remote operators on a cloud
router, the site router connected to the cloud one): the link from another router is the
subject of that router's certificate (``router.cloud``, ``router.site-a``), and it is
granted exactly the rules of the parties it speaks for (``via``): the site router lets the
cloud link do what its trainers and operators may, the cloud router lets a site's link do
what that site's robots may. So one site's router cannot speak for another site's robots,
and each robot is still held to its own keys by the router it connects to. A router link
is also told of every subscription here (``router_rules``): a trainer's subscription of
all robots' frames must reach the site router for r1's frames to be sent up, and a
declaration carries no data.

A robot's ROS 2 topics stay on the robot: the routers carry rangeteach's keys only.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping, Sequence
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
        _rule(
            f"{p}-token",
            ["liveliness_token"],
            "ingress",
            [keys.alive_trainer(trainer), keys.channels_owned_by(trainer)],
        ),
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


Party = tuple[Role, str]  # ("robot", "r7")
# The roles with rules of their own; a router has only those of the parties it speaks for.
PARTY_RULES: Mapping[str, Callable[[str], list[dict[str, Any]]]] = {
    "robot": robot_rules,
    "trainer": trainer_rules,
    "operator": operator_rules,
}


def router_rules(router: str) -> list[dict[str, Any]]:
    """What another router's link is told beyond its parties' rules: this router's
    subscriptions, so that it forwards what they match (data stays under the parties')."""
    interests = [keys.ALL_KEYS]
    return [_rule(f"router-{router}-told", ["declare_subscriber"], "egress", interests)]


def _rules_of(parties: Sequence[Party]) -> list[dict[str, Any]]:
    return [rule for role, name in parties for rule in PARTY_RULES[role](name)]


def access_control(
    robots: Sequence[str],
    trainers: Sequence[str],
    operators: Sequence[str],
    via: Mapping[str, Sequence[Party]] | None = None,
) -> dict[str, Any]:
    """Zenoh's ``access_control`` section for a router of this fleet (deny by default):
    the parties that connect to it, and ``via``: each other router whose link speaks for
    the parties behind it."""
    speakers: list[tuple[Role, str, list[dict[str, Any]]]] = [
        *(("robot", r, robot_rules(r)) for r in robots),
        *(("trainer", t, trainer_rules(t)) for t in trainers),
        *(("operator", o, operator_rules(o)) for o in operators),
        *(
            ("router", router, [*_rules_of(behind), *router_rules(router)])
            for router, behind in (via or {}).items()
        ),
    ]
    rules: dict[str, dict[str, Any]] = {}  # by id: a party behind a router and also direct
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    for role, name, granted in speakers:
        rules.update((rule["id"], rule) for rule in granted)
        subject = f"{role}-{name}"
        subjects.append({"id": subject, "cert_common_names": [common_name(role, name)]})
        policies.append({"rules": [r["id"] for r in granted], "subjects": [subject]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": list(rules.values()),
        "subjects": subjects,
        "policies": policies,
    }
