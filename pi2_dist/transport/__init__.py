"""Zenoh underneath: sessions and their configuration (:mod:`.session`), the router (:mod:`.router`),
TLS, passwords and ACLs for a secured network (:mod:`.secure`)."""
