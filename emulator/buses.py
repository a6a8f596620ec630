"""The emulator's own side of a bus: which nodes each bus hosts (``--bus …,nodes=5-8``).

Choosing and opening a bus (python-can flags, configuration precedence, the interface-local default
``udp_multicast`` group) is :mod:`dbc.transport`, shared with ``ieha-ctl`` so the two sides meet without
options; import it from there. Here: a :class:`BusSpec` that carries the nodes hosted on it, the
``resolve`` functions that add them, and the ``--bus`` text. Keeping a bus alive (a lost bus, reopening
with back-off) is the runner's (:mod:`emulator.runner`).
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from typing import Any

from can.util import cast_from_string

from dbc import transport as _shared


@dataclass
class BusSpec(_shared.BusSpec):
    """A :class:`dbc.transport.BusSpec` and the nodes hosted on this bus (None: the run's ``--nodes``)."""

    nodes: list[int] | None = None


def resolve(*args: Any, nodes: list[int] | None = None, **kwargs: Any) -> BusSpec:
    """:func:`dbc.transport.resolve` (command line > python-can config > project default), with nodes."""
    return BusSpec(**vars(_shared.resolve(*args, **kwargs)), nodes=nodes)


def resolve_args(args: argparse.Namespace, nodes: list[int] | None = None) -> BusSpec:
    """The bus of the ``-i -c -b --fd --data-bitrate --bus-kwargs`` options in ``args``, with nodes."""
    return BusSpec(**vars(_shared.resolve_args(args)), nodes=nodes)


def parse_bus_spec(text: str) -> dict[str, Any]:
    """``--bus interface=socketcan,channel=vcan1,nodes=5-8[,bitrate=..][,port=..]`` -> resolve() kwargs.

    Keys other than interface/channel/bitrate/data_bitrate/fd/nodes go to ``can.Bus`` as keyword args.
    """
    out: dict[str, Any] = {"kwargs": {}}
    for part in filter(None, text.split(",")):
        if "=" not in part:
            raise ValueError(f"--bus {text!r}: {part!r} is not KEY=VALUE")
        k, v = part.split("=", 1)
        k = k.strip().replace("-", "_")
        if k in ("interface", "channel"):
            out[k] = v
        elif k in ("bitrate", "data_bitrate"):
            try:
                out[k] = int(v)
            except ValueError:
                raise ValueError(f"--bus {text!r}: {k}={v!r} is not an integer") from None
        elif k == "fd":
            out[k] = v.lower() in ("1", "true", "yes")
        elif k == "nodes":
            out[k] = _shared.parse_nodes(v.replace(";", ","))
        else:
            out["kwargs"][k] = cast_from_string(v)
    return out
