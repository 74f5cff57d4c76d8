"""open_source: build a hardware or replay PoseSource by kind (the "sim" kind is the runtime's).

Options come from the experiment's `mocap:` section (extra keys, e.g. `mocap: {vicon_udp:
{port: 51001}}`), overridden by keyword options. Subject names are RobotConfig.subject.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

from fiedler.agent.config import ExperimentConfig
from fiedler.agent.interfaces import PoseSource
from fiedler.mocap.errors import MocapSourceError

KINDS = ("vicon-udp", "replay", "datastream")
_SECTION = {"vicon-udp": "vicon_udp", "replay": "replay", "datastream": "datastream"}


def _vicon_udp(names: list[str], opts: dict[str, Any]) -> PoseSource:
    from fiedler.mocap.udp_source import ViconUdpSource
    return ViconUdpSource(names=names, **opts)


def _replay(names: list[str], opts: dict[str, Any]) -> PoseSource:
    from fiedler.mocap.csv_replay import CsvReplaySource
    if "path" not in opts:
        raise MocapSourceError("the 'replay' source needs path=<Nexus/Tracker CSV export>")
    return CsvReplaySource(names=names, **opts)


def _datastream(names: list[str], opts: dict[str, Any]) -> PoseSource:
    from fiedler.mocap.datastream_source import DataStreamSource
    if "hostname" not in opts:
        raise MocapSourceError("the 'datastream' source needs hostname=<Vicon host>")
    return DataStreamSource(names=names, **opts)


_BUILDERS: dict[str, Callable[[list[str], dict[str, Any]], PoseSource]] = {
    "vicon-udp": _vicon_udp, "replay": _replay, "datastream": _datastream,
}


def open_source(kind: str, *, config: ExperimentConfig, **options: Any) -> PoseSource:
    """A PoseSource of `kind` ("vicon-udp", "replay", "datastream") for config's robots.

    Raises MocapSourceError for an unknown kind or unusable options; the sources' own errors
    (OSError on bind, ReplayFormatError, MocapConnectError) pass through with their messages.
    """
    if kind == "sim":
        raise MocapSourceError("the 'sim' source is provided by the runtime (fiedler mocap), "
                               f"not by mocap.sources; hardware kinds are {list(KINDS)}")
    builder = _BUILDERS.get(kind)
    if builder is None:
        raise MocapSourceError(f"unknown mocap source kind {kind!r}; known: {list(KINDS)}")
    extra = config.mocap.model_extra or {}
    section = extra.get(_SECTION[kind], {})
    if not isinstance(section, Mapping):
        raise MocapSourceError(f"mocap.{_SECTION[kind]} must be a mapping, got {section!r}")
    opts = {**section, **options}
    names = [r.subject for r in config.robots]
    try:
        return builder(names, opts)
    except TypeError as err:
        raise MocapSourceError(f"bad options for the {kind!r} source {sorted(opts)}: {err}") \
            from None
