"""The lab router's configuration: who may put what (pure: the config as a dict).

Deny by default, by user name (the router's user-password authentication, `koi secrets`), and
for the policy and the radio by their TLS client certificate too (mutual TLS on the router's TLS
listener): their rules need both, so a policy or radio that connects over plain TCP moves
nothing. Everyone authenticated may subscribe, query and liveliness-query under the prefixes,
and gets every message delivered; each identity may declare its own services' liveliness tokens
and queryables and reply from them (`koi/svc/<service>/**`), and put only on:

| identity | may put |
| --- | --- |
| policy | `koi/*/action` |
| sim | `koi/*/pose`, `koi/*/truth` |
| tracker | `koi/*/pose` |
| guidance | `koi/*/obs` |
| task | `koi/*/path`, `koi/*/reset`, `koi/*/arm`; its queryable `koi/*/task` and replies |
| radio | `koi/*/telemetry`, `koi/*/applied` (the firmware emulator runs as radio too) |
| trainer | `koi/policy/*` (`koi train --publish`, `koi policy push`) |
| replay | only under `replay/**` (`koi replay --prefix replay`) |
| record, viewer | nothing |

Listeners: `tcp/127.0.0.1:7447` (user-password; everyone but the policy and the radio) and
`tls/127.0.0.1:7448` (TLS with client certificates: the policy and the radio; anyone else with a
certificate from the lab's CA may use it too). Multicast scouting is off. `koi router` adds the
files from `$KOI_SECRETS` (the dictionary, the router's certificate and key, the CA).
`deploy/router.json5` is this configuration written out (a test keeps the two the same).
"""

from __future__ import annotations

import json

PREFIX = "koi"
REPLAY_PREFIX = "replay"
TCP_LISTEN = "tcp/127.0.0.1:7447"
TLS_LISTEN = "tls/127.0.0.1:7448"

PUTS = {
    "policy": ["koi/*/action"],
    "sim": ["koi/*/pose", "koi/*/truth"],
    "tracker": ["koi/*/pose"],
    "guidance": ["koi/*/obs"],
    "task": ["koi/*/path", "koi/*/reset", "koi/*/arm"],
    "radio": ["koi/*/telemetry", "koi/*/applied"],
    "trainer": ["koi/policy/*"],
    "replay": [],
    "record": [],
    "viewer": [],
}
"""What each identity may put (key expressions)."""

SERVICES = {"radio": ["radio", "emulator"], "task": ["up", "task"], "trainer": ["train", "trainer"]}
"""The services (liveliness token names) each identity runs, when not just its own name."""

MTLS = ("policy", "radio")
"""Identities whose rules also need their TLS client certificate."""


def _rule(rid: str, messages: list[str], keys: list[str], flows=("ingress",)) -> dict:
    return {"id": rid, "messages": messages, "flows": list(flows), "permission": "allow", "key_exprs": keys}


def access_control() -> dict:
    """The `access_control` block."""
    everywhere = [f"{PREFIX}/**", f"{REPLAY_PREFIX}/**"]
    rules = [
        _rule("read", ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query", "query"], everywhere),
        _rule("deliver", ["put", "delete", "query", "reply", "declare_subscriber", "declare_queryable",
                          "liveliness_token", "declare_liveliness_subscriber", "liveliness_query"], everywhere, ("egress",)),
        _rule("replay", ["put", "delete", "liveliness_token", "declare_queryable", "reply"], [f"{REPLAY_PREFIX}/**"]),
    ]
    subjects = [{"id": "everyone"}]
    policies = [{"id": "everyone", "rules": ["read", "deliver"], "subjects": ["everyone"]}]
    for name, puts in PUTS.items():
        own = [f"{PREFIX}/svc/{svc}/**" for svc in SERVICES.get(name, [name])]
        mine = [f"{name}.own"]
        rules.append(_rule(f"{name}.own", ["liveliness_token", "declare_queryable", "reply"], own))
        if puts:
            rules.append(_rule(f"{name}.put", ["put"], puts))
            mine.append(f"{name}.put")
        if name == "task":
            rules.append(_rule("task.queryable", ["declare_queryable", "reply"], ["koi/*/task"]))
            mine.append("task.queryable")
        if name == "replay":
            mine.append("replay")
        subject = {"id": name, "usernames": [name]}
        if name in MTLS:
            subject["cert_common_names"] = [name]
        subjects.append(subject)
        policies.append({"id": name, "rules": mine, "subjects": [name]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


def router_config() -> dict:
    """The router's whole configuration (without the secrets' paths, which `koi router` adds)."""
    return {
        "mode": "router",
        "listen": {"endpoints": [TCP_LISTEN, TLS_LISTEN]},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"link": {"tls": {"enable_mtls": True, "verify_name_on_connect": True}}},
        "access_control": access_control(),
    }


def render() -> str:
    """deploy/router.json5's text."""
    head = ["// The lab router: deny by default, each identity may put only its own topics.",
            "// Generated from koi.services.router.acl (a test keeps them the same); see that module for the table.",
            "// Run: KOI_SECRETS=DIR koi router --config deploy/router.json5 (it adds the dictionary and TLS files).", ""]
    return "\n".join(head) + json.dumps(router_config(), indent=2) + "\n"
