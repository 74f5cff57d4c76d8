"""The mocap exception tree. Every message carries the bad value.

    MocapError
    ├── MocapParseError            one Tracker UDP datagram is unusable (vicon_datagram.py)
    │   ├── TruncatedHeader        fewer than the 5 header bytes
    │   ├── ItemCountMismatch      ItemsInBlock disagrees with the datagram length
    │   ├── BadItemSize            ItemDataSize != 72
    │   ├── UnknownItemId          ItemID != 0 (only objects are defined)
    │   ├── BadItemName            non-ASCII, control characters, empty, unterminated, duplicate
    │   ├── NonFiniteValue         NaN or ±inf in a translation or rotation
    │   └── DegenerateHeading      body x-axis (nearly) vertical: no planar heading exists
    ├── ReplayFormatError          a CSV export that cannot be replayed (csv_replay.py)
    ├── MocapConnectError          a live source that cannot be reached (datastream_source.py)
    └── MocapSourceError           open_source(): unknown kind or bad options (sources.py)
"""

from __future__ import annotations


class MocapError(Exception):
    """Base class of every mocap/ error."""


class MocapParseError(MocapError):
    """A Tracker UDP datagram that cannot be used. `value` is the offending value."""

    reason = "malformed"

    def __init__(self, message: str, value: object = None) -> None:
        super().__init__(message)
        self.value = value


class TruncatedHeader(MocapParseError):
    reason = "truncated_header"


class ItemCountMismatch(MocapParseError):
    reason = "item_count_mismatch"


class BadItemSize(MocapParseError):
    reason = "bad_item_size"


class UnknownItemId(MocapParseError):
    reason = "unknown_item_id"


class BadItemName(MocapParseError):
    reason = "bad_item_name"


class NonFiniteValue(MocapParseError):
    reason = "non_finite_value"


class DegenerateHeading(MocapParseError):
    reason = "degenerate_heading"


class ReplayFormatError(MocapError):
    """A CSV export that is not a replayable rigid-body export; the message says what was found."""


class MocapConnectError(MocapError):
    """A live mocap server that did not answer in time."""


class MocapSourceError(MocapError):
    """open_source() was asked for an unknown kind or given unusable options."""
