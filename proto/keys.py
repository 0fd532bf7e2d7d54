"""Key expressions of the wire contract.

Per fish: `<prefix>/<fish>/pose|obs|action|path|reset|arm|telemetry|applied|truth` (truth carries
the pose type), and the queryable
`<prefix>/<fish>/task`. Per service instance: the liveliness token
`<prefix>/svc/<service>/<instance>` and the queryable `<prefix>/svc/<service>/<instance>/info`.
"""

from __future__ import annotations

from dataclasses import dataclass

FISH_TOPICS = ("pose", "obs", "action", "path", "reset", "task", "arm", "telemetry", "applied", "truth")
TOPIC_TYPES = {"truth": "pose"}
"""Topics whose message type has another name (every other topic carries the type of its name)."""


def topic_type(topic: str) -> str:
    """The message type carried on a fish topic: `truth` carries pose, the rest their own name."""
    return TOPIC_TYPES.get(topic, topic)
_FORBIDDEN = set("/*$#?")


def check_chunk(what: str, value: str) -> str:
    """Return `value` if it is a valid single key-expression chunk, else raise ValueError."""
    if not value or any(c in _FORBIDDEN for c in value) or value.strip() != value:
        raise ValueError(f"{what} {value!r} is not a valid key chunk (non-empty, no '/', '*', '$', '#', '?')")
    return value


@dataclass(frozen=True)
class Keys:
    """The key expressions for one prefix (default "koi")."""

    prefix: str = "koi"

    def __post_init__(self) -> None:
        for part in self.prefix.split("/"):
            check_chunk("prefix", part)

    def fish(self, fish: str, topic: str) -> str:
        """`<prefix>/<fish>/<topic>` for topic in pose, obs, action, path, reset (and task, a queryable)."""
        if topic not in FISH_TOPICS:
            raise ValueError(f"unknown topic {topic!r}")
        return f"{self.prefix}/{check_chunk('fish', fish)}/{topic}"

    def token(self, service: str, instance: str) -> str:
        """Liveliness token of a running service instance."""
        return f"{self.prefix}/svc/{check_chunk('service', service)}/{check_chunk('instance', instance)}"

    def info(self, service: str, instance: str) -> str:
        """Queryable answering the instance's version, effective config and counters."""
        return self.token(service, instance) + "/info"

    def infos(self, service: str) -> str:
        """The info queryables of every instance of `service` (a key expression, for a query)."""
        return f"{self.prefix}/svc/{check_chunk('service', service)}/*/info"

    @property
    def all_infos(self) -> str:
        """The info queryables of every instance of every service (a key expression, for a query)."""
        return f"{self.prefix}/svc/*/*/info"

    def policy(self, name: str) -> str:
        """`<prefix>/policy/<name>`: learned policies for the policy services serving `name`."""
        return f"{self.prefix}/policy/{check_chunk('policy name', name)}"

    @property
    def all_tokens(self) -> str:
        return f"{self.prefix}/svc/*/*"

    def topic_of(self, key: str) -> str | None:
        """The message type carried on `key` ("pose", ...), or None if the key is not a fish topic."""
        parts = key.split("/")
        if key.startswith(self.prefix + "/") and parts[-1] in FISH_TOPICS and len(parts) == len(self.prefix.split("/")) + 2:
            return topic_type(parts[-1])
        if parts[-1] == "info" and "svc" in parts:
            return "info"
        if len(parts) >= 2 and parts[-2] == "policy":
            return "policy"
        return None
