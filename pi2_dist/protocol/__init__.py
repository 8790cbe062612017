"""The wire protocol, v1: key expressions (:mod:`.keys`) and the msgpack messages (:mod:`.codec`).

What ``docs/protocol.md`` describes; a worker in any language implements it. Imports only ``core``.
"""
