"""The transport layer's interface: its error types and the message protocol.

Everything that crosses a process boundary in rtdom is a :class:`Message` (msgpack map with a
schema version, see :mod:`rtdom.transport.messages`) carried by Zenoh
(:mod:`rtdom.transport.session`), or a fixed-size float64 vector in a shared-memory seqlock
channel (:mod:`rtdom.transport.shm_channel`).

Error types, by who has to handle them:

- :class:`MessageError` — bytes that are not a valid message (or a message object built with
  invalid fields). Decoding raises this and nothing else, whatever the input.
- :class:`TransportError` — the Zenoh side failed: no queryable answered, the request timed
  out (:class:`RequestTimeout`), or a session could not be opened.
- :class:`ChannelError` — a shared-memory channel cannot be created or attached
  (:class:`ChannelNotFoundError` when the writer has not created it yet).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any, ClassVar, Self


class MessageError(ValueError):
    """A message that cannot be decoded or built. ``str()`` is one readable line.

    ``field`` names the offending field as ``"Type.field"`` (``"message"`` for problems with
    the whole payload, such as garbage bytes or an oversize payload), ``reason`` says what is
    wrong with it.
    """

    def __init__(self, field: str, reason: str) -> None:
        self.field = field
        self.reason = reason
        super().__init__(f"{field}: {reason}")


class TransportError(RuntimeError):
    """A Zenoh operation failed (no responder, session closed, listener cannot bind …)."""


class RequestTimeout(TransportError):
    """A query got no reply within its timeout."""


class ChannelError(RuntimeError):
    """A shared-memory channel cannot be created or attached (wrong size, stale segment …)."""


class ChannelNotFoundError(ChannelError, FileNotFoundError):
    """A reader attached to a shared-memory channel that no writer has created."""


class Message(ABC):
    """A versioned msgpack message: ``encode() -> bytes`` and ``decode(bytes) -> Self``.

    Concrete messages are frozen dataclasses; constructing one validates every field (raising
    :class:`MessageError`), so an invalid message cannot be encoded and sent, and decoding
    runs the same checks on what arrives.
    """

    #: Cap on the encoded size [bytes]; decoding refuses larger payloads before parsing.
    MAX_BYTES: ClassVar[int]

    @abstractmethod
    def encode(self) -> bytes:
        """The msgpack bytes of this message."""

    @classmethod
    @abstractmethod
    def decode(cls, data: bytes | bytearray | memoryview) -> Self:
        """Parse and validate ``data``. Raises :class:`MessageError` (only)."""

    @abstractmethod
    def to_map(self) -> dict[str, Any]:
        """The msgpack-ready map (with ``"v"`` and ``"type"``)."""
