"""The router is a Zenoh session in router mode: its own Zenoh file."""
DEFAULTS = {"listen_note": "endpoints come from zenoh.config / zenoh.listen"}
COMMON_OVERRIDES = {"zenoh": {"config": "deploy/zenoh/router.json5"}}
