"""The small runtime every Koi service stands on: flags, session, liveliness, info, event loop."""

from koi.services.runtime.flags import FlagError, add_zenoh_flags, open_session, zenoh_config
from koi.services.runtime.node import Node, fish_infos, query_info

__all__ = ["FlagError", "Node", "add_zenoh_flags", "fish_infos", "open_session", "query_info", "zenoh_config"]
