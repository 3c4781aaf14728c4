"""Checkpoints: the pipeline's whole state at a cycle, so a replay can start there.

A :class:`~replay.vehicle.pipeline.PipelineState` is nested NamedTuples whose leaves are floats,
ints (IntEnums among them) and bools.  It is walked generically, by recursion over each
NamedTuple's ``_fields``, so a field added to any of the states later is in every
checkpoint without a change here.  The ride loop records one every
``checkpoint_interval_s`` of samples and at cycle 0 (``/htv/checkpoint``,
docs/log-format.md): the state *before* that cycle's ``Pipeline.output`` — what it
receives — and the ride loop's own carried inputs (:class:`LoopState`).

Three forms of one state: the NamedTuples; flat ``(paths, values)`` (the recorder packs
the values into its ring on the control thread, :func:`flat_values`; the paths go with
them, :func:`layout`); the nested dict of the log message (:func:`nested`), rebuilt into
the current code's NamedTuples by :func:`rebuild` against a template of those classes.
"""

from __future__ import annotations

import enum
from typing import NamedTuple


class CheckpointMismatch(ValueError):
    """A logged checkpoint whose fields are not those of this code's state classes (one line)."""


class LoopState(NamedTuple):
    """What the ride loop carries from cycle to cycle besides the pipeline state, which
    a replay recomputes and checks: the previous cycle's sample sequence number
    (``previous_seq``, None before the first; :func:`htv_hw.sequence.classify`) and the
    lateness measurement's smallest offset and last timestamp
    (:class:`replay.vehicle.ride.Lateness`: ``best_ns`` [ns, None before the first sample],
    ``last_t_ns`` [ns])."""

    previous_seq: int | None
    best_ns: int | None
    last_t_ns: int


def _is_state(value) -> bool:
    return isinstance(value, tuple) and hasattr(value, "_fields")


def flat_values(state: tuple, values: list, types: list) -> None:
    """Append the leaves of ``state`` (depth first, in field order) to ``values`` and the
    type of every node, inner and leaf, to ``types`` (the key of its :func:`layout`)."""
    types.append(type(state))
    for value in state:
        if isinstance(value, tuple):
            flat_values(value, values, types)
        else:
            values.append(value)
            types.append(type(value))


#: the struct code of each leaf type: float64, int64, bool
_CODES = ((bool, "?"), (int, "q"), (float, "d"))


def layout(state: tuple) -> tuple[tuple[str, ...], str]:
    """The dotted path of every leaf of ``state`` and the struct codes of their types, in
    :func:`flat_values` order.  Raises :class:`CheckpointMismatch` for a leaf that is no
    float, int or bool."""
    paths: list[str] = []
    codes: list[str] = []

    def walk(node, prefix: str) -> None:
        for name, value in zip(node._fields, node):
            if _is_state(value):
                walk(value, f"{prefix}{name}.")
                continue
            code = next((c for kind, c in _CODES if isinstance(value, kind)), None)
            if code is None:
                raise CheckpointMismatch(f"state field {prefix}{name} is a {type(value).__name__}, "
                                         "not a float, int or bool")
            paths.append(prefix + name)
            codes.append(code)

    walk(state, "")
    return tuple(paths), "".join(codes)


def nested(paths: tuple[str, ...], values) -> dict:
    """The nested dict of leaves ``values`` at dotted ``paths`` (the log message's form)."""
    root: dict = {}
    for path, value in zip(paths, values):
        *parents, name = path.split(".")
        node = root
        for parent in parents:
            node = node.setdefault(parent, {})
        node[name] = value
    return root


def as_dict(state: tuple) -> dict:
    """``state`` as the nested dict of its fields (the log message's form)."""
    return {name: as_dict(value) if _is_state(value) else value for name, value in zip(state._fields, state)}


def leaves(data: dict, prefix: str = "") -> dict:
    """{dotted path: leaf} of a nested dict."""
    flat = {}
    for name, value in data.items():
        if isinstance(value, dict):
            flat.update(leaves(value, f"{prefix}{name}."))
        else:
            flat[prefix + name] = value
    return flat


def rebuild(template: tuple, data, path: str = ""):
    """The state of ``template``'s classes (NamedTuples, IntEnums) with the values of the
    nested dict ``data``, field by field.  Raises :class:`CheckpointMismatch` naming the
    first NamedTuple whose fields differ from the checkpoint's, or a value of the wrong
    kind."""
    where = path.rstrip(".") or "the state"
    if not isinstance(data, dict):
        raise CheckpointMismatch(f"checkpoint field {where} is not an object")
    fields = template._fields
    missing = [name for name in fields if name not in data]
    unknown = [name for name in data if name not in fields]
    if missing or unknown:
        raise CheckpointMismatch(
            f"the checkpoint's fields of {where} ({type(template).__name__}) are not this code's: "
            + "; ".join(part for part in (f"missing {', '.join(missing)}" if missing else "",
                                          f"unknown {', '.join(unknown)}" if unknown else "") if part))
    values = []
    for name, like in zip(fields, template):
        value = data[name]
        if _is_state(like):
            values.append(rebuild(like, value, f"{path}{name}."))
        elif type(value) not in (float, int, bool):
            raise CheckpointMismatch(f"checkpoint field {path}{name} is {value!r}, not a number")
        elif isinstance(like, enum.Enum):
            try:
                values.append(type(like)(value))
            except ValueError:
                raise CheckpointMismatch(f"checkpoint field {path}{name} = {value!r} is no "
                                         f"{type(like).__name__}") from None
        else:
            values.append(value)
    return type(template)._make(values)
