"""The distributed rollout service over Zenoh: key expressions, wire codec, sessions, scheduling, router.

See ``docs/protocol.md`` for the protocol a worker in any language implements.
"""
