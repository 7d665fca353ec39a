"""Transport: versioned msgpack messages, Zenoh sessions and key expressions, shm channels.

- :mod:`rtdom.transport.base` — error types and the :class:`~rtdom.transport.base.Message`
  interface.
- :mod:`rtdom.transport.messages` — the message schemas (features, goals, commands, state,
  events, RGB-D frames).
- :mod:`rtdom.transport.keys` — the ``rtdom/{robot}/…`` key expressions and shm names.
- :mod:`rtdom.transport.config` — the ``[zenoh]`` config section.
- :mod:`rtdom.transport.session` — sessions, latest-value subscriber, publishers, query
  server and client.
- :mod:`rtdom.transport.shm_channel` — the 250 Hz shared-memory seqlock channel.
- :mod:`rtdom.transport.follower` — a channel reader that follows a restarted writer.
- :mod:`rtdom.transport.testing` — real-session helpers for tests and benchmarks.

Importing this package imports nothing heavy; import the submodule you need.
"""
