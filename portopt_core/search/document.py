"""The search output, ``portopt.search/1``, as typed records: read and written here.

:class:`SearchDocument` holds the search's ports (:class:`PortEntry`), its optima, Table I
(:class:`TableRow`) and ``stats``; a port holds its ``metrics``, ``errors``, ``clearance``,
``organs`` and ``resilience`` blocks. Each record keeps the keys it does not model in
``extra`` and the document's key order in ``key_order``, and every value as parsed (no
number converted), so reading a file ``portopt search --out`` wrote and writing it back
with :meth:`SearchDocument.to_json` gives the same bytes. A modelled key the document
lacks reads as None (:meth:`has` tells absent from null). Units: the contract's (m, deg,
m/s), named in the keys.
"""

from __future__ import annotations

import copy
import functools
import json
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, fields
from numbers import Integral, Real
from typing import Any, TypeVar

from ..errors import InputError
from .summary import SCHEMA, Key, key

__all__ = [
    "JSON_INDENT",
    "BaseBlock",
    "ClearanceBlock",
    "ErrorsBlock",
    "LinkEntry",
    "MetricsBlock",
    "NeighbourEntry",
    "OrganEntry",
    "OrgansBlock",
    "PortEntry",
    "RefinedBlock",
    "RefinedEntry",
    "ResilienceBlock",
    "SearchDocument",
    "SearchDocumentError",
    "StatsBlock",
    "TableRow",
    "as_port_entry",
    "as_search_document",
]

#: ``json.dumps`` indent of the written document (``portopt search --out`` writes through
#: :func:`portopt_core.files.write_json_atomic`: indent 1, strict JSON, a final newline).
JSON_INDENT = 1


class SearchDocumentError(InputError, TypeError):
    """A search document value of the wrong JSON type; the message names its path."""


_R = TypeVar("_R", bound="_Record")
_SCALARS = (str, int, float, bool, type(None))


class _Mistyped(Exception):
    """A value of the wrong type, its path filled in as it propagates up the records."""

    def __init__(self, want: str, value: Any) -> None:
        self.want, self.value, self.path = want, value, ""

    def at(self, step: str) -> _Mistyped:
        self.path = step + self.path
        return self


def _is_number(v: Any) -> bool:
    t = type(v)
    return t is float or t is int or (isinstance(v, Real) and not isinstance(v, bool))


def _is_count(v: Any) -> bool:
    return type(v) is int or (isinstance(v, Integral) and not isinstance(v, bool))


def _copy(v: Any) -> Any:
    """A JSON value the record owns (containers copied, scalars shared)."""
    return v if isinstance(v, _SCALARS) else copy.deepcopy(v)


@dataclass(frozen=True)
class _Codec:
    read: Callable[[Any], Any]
    write: Callable[[Any], Any]


def _checked(test: Callable[[Any], bool], want: str) -> _Codec:
    def read(v: Any) -> Any:
        if v is None or test(v):
            return v
        raise _Mistyped(want, v)

    return _Codec(read, lambda v: v)


def _sequence(test: Callable[[Any], bool], want: str) -> _Codec:
    def read(v: Any) -> tuple | None:
        if v is None:
            return None
        if isinstance(v, (list, tuple)) and all(test(x) for x in v):
            return tuple(v)
        raise _Mistyped(want, v)

    return _Codec(read, lambda v: None if v is None else list(v))


_NUMBER = _checked(_is_number, "a number")
_COUNT = _checked(_is_count, "an integer")
_TEXT = _checked(lambda v: isinstance(v, str), "a string")
_FLAG = _checked(lambda v: isinstance(v, bool), "true or false")
_VECTOR = _sequence(_is_number, "a list of numbers")
_TEXTS = _sequence(lambda v: isinstance(v, str), "a list of strings")
_RAW = _Codec(_copy, _copy)


def _one(cls: type[_Record]) -> _Codec:
    def read(v: Any) -> Any:
        return None if v is None else cls._read(v)

    return _Codec(read, lambda r: None if r is None else r.to_dict())


def _many(cls: type[_Record]) -> _Codec:
    def read(v: Any) -> tuple | None:
        if v is None:
            return None
        if not isinstance(v, (list, tuple)):
            raise _Mistyped("a list", v)
        out = []
        for i, x in enumerate(v):
            try:
                out.append(cls._read(x))
            except _Mistyped as err:
                raise err.at(f"[{i}]") from None
        return tuple(out)

    return _Codec(read, lambda rs: None if rs is None else [r.to_dict() for r in rs])


def _f(codec: _Codec) -> Any:
    """A modelled key: its codec, None when absent."""
    return field(default=None, metadata={"codec": codec})


@functools.cache
def _codecs(cls: type) -> dict[str, _Codec]:
    return {f.name: f.metadata["codec"] for f in fields(cls) if "codec" in f.metadata}


@dataclass(frozen=True, kw_only=True)
class _Record:
    """A JSON object: modelled keys as fields, the rest in ``extra``, in ``key_order``."""

    extra: Mapping[str, Any] = field(default_factory=dict)
    key_order: tuple[str, ...] = field(default=(), repr=False)

    @classmethod
    def from_dict(cls: type[_R], d: Mapping[str, Any], where: str = "") -> _R:
        """The record of JSON object ``d``; SearchDocumentError names a mistyped value by
        its path (after ``where``)."""
        try:
            return cls._read(d)
        except _Mistyped as err:
            path = (where + err.path).lstrip(".") or "document"
            raise SearchDocumentError(
                f"{path}: expected {err.want}, got {err.value!r:.60}"
            ) from None

    @classmethod
    def _read(cls: type[_R], d: Any) -> _R:
        if type(d) is not dict and not isinstance(d, Mapping):
            raise _Mistyped("an object", d)
        codecs = _codecs(cls)
        values: dict[str, Any] = {}
        extra: dict[str, Any] = {}
        for k, v in d.items():
            c = codecs.get(k)
            if c is None:
                extra[k] = _copy(v)
                continue
            try:
                values[k] = c.read(v)
            except _Mistyped as err:
                raise err.at(f".{k}") from None
        return cls(**values, extra=extra, key_order=tuple(d))

    def to_dict(self) -> dict[str, Any]:
        """The JSON object: ``key_order`` first, then modelled fields set (not None) and
        extra keys that it does not list (a record built in code)."""
        codecs = _codecs(type(self))
        out: dict[str, Any] = {}
        for k in self.key_order:
            if k in codecs:
                out[k] = codecs[k].write(getattr(self, k))
            elif k in self.extra:
                out[k] = _copy(self.extra[k])
        for k, c in codecs.items():
            if k not in out and getattr(self, k) is not None:
                out[k] = c.write(getattr(self, k))
        for k, v in self.extra.items():
            if k not in out:
                out[k] = _copy(v)
        return out

    def __bool__(self) -> bool:
        """False for an empty JSON object, as for a dict."""
        return bool(self.key_order or self.extra) or any(
            getattr(self, k) is not None for k in _codecs(type(self))
        )

    def has(self, name: str) -> bool:
        """Whether the object holds key ``name`` (null counts; in code: not None)."""
        if self.key_order:
            return name in self.key_order
        return name in self.extra or getattr(self, name, None) is not None


@dataclass(frozen=True, kw_only=True)
class MetricsBlock(_Record):
    """A port's ``metrics``: the six aggregates, F (and, in Table I rows, F*); the robot's
    ``clearance_m`` and the tool's ``organ_clearance_m`` [m] when checked."""

    c_mean: float | None = _f(_NUMBER)
    c_max: float | None = _f(_NUMBER)
    dex_mean: float | None = _f(_NUMBER)
    dex_min: float | None = _f(_NUMBER)
    s_mean: float | None = _f(_NUMBER)
    s_max: float | None = _f(_NUMBER)
    F: float | None = _f(_NUMBER)
    F_star: float | None = _f(_NUMBER)
    clearance_m: float | None = _f(_NUMBER)
    organ_clearance_m: float | None = _f(_NUMBER)


@dataclass(frozen=True, kw_only=True)
class ErrorsBlock(_Record):
    """A port's ``errors``: worst RCM / tip errors [m], the binding link and organ."""

    rcm_max_m: float | None = _f(_NUMBER)
    tip_max_m: float | None = _f(_NUMBER)
    tip_cut_max_m: float | None = _f(_NUMBER)
    rcm_reach_m: float | None = _f(_NUMBER)
    clearance_link: str | None = _f(_TEXT)
    organ: str | None = _f(_TEXT)


@dataclass(frozen=True, kw_only=True)
class LinkEntry(_Record):
    """One robot part of ``clearance.links``: its smallest signed distance and margin [m]."""

    link: str | None = _f(_TEXT)
    label: str | None = _f(_TEXT)
    min_m: float | None = _f(_NUMBER)
    margin_m: float | None = _f(_NUMBER)
    step: int | None = _f(_COUNT)
    phase: str | None = _f(_TEXT)


@dataclass(frozen=True, kw_only=True)
class ClearanceBlock(_Record):
    """A port's ``clearance``: the binding link's (``link``, a label) smallest signed
    distance ``min_m`` [m] (< 0: inside), where and when [s], and every link's."""

    min_m: float | None = _f(_NUMBER)
    link: str | None = _f(_TEXT)
    obstacle: str | None = _f(_TEXT)
    part: str | None = _f(_TEXT)
    step: int | None = _f(_COUNT)
    t_s: float | None = _f(_NUMBER)
    phase: str | None = _f(_TEXT)
    robot_point_m: tuple[float, ...] | None = _f(_VECTOR)
    obstacle_point_m: tuple[float, ...] | None = _f(_VECTOR)
    evaluated_steps: int | None = _f(_COUNT)
    links: tuple[LinkEntry, ...] | None = _f(_many(LinkEntry))


@dataclass(frozen=True, kw_only=True)
class OrganEntry(_Record):
    """One organ of ``organs.organs``: the tool's closest approach ``clearance_m`` [m]."""

    name: str | None = _f(_TEXT)
    displaceable: bool | None = _f(_FLAG)
    clearance_m: float | None = _f(_NUMBER)
    step: int | None = _f(_COUNT)
    phase: str | None = _f(_TEXT)
    part: str | None = _f(_TEXT)
    point_m: tuple[float, ...] | None = _f(_VECTOR)
    through_m: float | None = _f(_NUMBER)


@dataclass(frozen=True, kw_only=True)
class OrgansBlock(_Record):
    """A port's ``organs``: the binding ``organ`` and its clearance ``min_m`` [m], the
    ``tolerance_m`` [m], every checked organ's approach."""

    min_m: float | None = _f(_NUMBER)
    organ: str | None = _f(_TEXT)
    tolerance_m: float | None = _f(_NUMBER)
    organs: tuple[OrganEntry, ...] | None = _f(_many(OrganEntry))

    def binding(self) -> OrganEntry | None:
        """The entry of the binding organ, None without one."""
        return next((o for o in self.organs or () if o.name == self.organ), None)


@dataclass(frozen=True, kw_only=True)
class NeighbourEntry(_Record):
    """One of a port's 12 neighbours (z [m], α [deg]); ``simulated`` False: skipped."""

    z_m: float | None = _f(_NUMBER)
    alpha_deg: float | None = _f(_NUMBER)
    feasible: bool | None = _f(_FLAG)
    reason: str | None = _f(_TEXT)
    metrics: MetricsBlock | None = _f(_one(MetricsBlock))
    simulated: bool | None = _f(_FLAG)
    extrapolated: bool | None = _f(_FLAG)


@dataclass(frozen=True, kw_only=True)
class ResilienceBlock(_Record):
    """A port's ``resilience`` (Algorithm 1): Δ1..Δ6, F*, the infeasible and unknown
    neighbour counts and (not in ``best``) the neighbours themselves."""

    deltas: tuple[float, ...] | None = _f(_VECTOR)
    F_star: float | None = _f(_NUMBER)
    infeasible_neighbours: int | None = _f(_COUNT)
    unknown_neighbours: int | None = _f(_COUNT)
    neighbours: tuple[NeighbourEntry, ...] | None = _f(_many(NeighbourEntry))


@dataclass(frozen=True, kw_only=True)
class BaseBlock(_Record):
    """The robot base a port of a search over bases was simulated from: its pose in the
    scene's world frame (``xyz_m`` [m], ``rpy_deg`` [deg]) and its ``offset`` from the
    scene's base ({dx_m, dy_m, dyaw_deg})."""

    xyz_m: tuple[float, ...] | None = _f(_VECTOR)
    rpy_deg: tuple[float, ...] | None = _f(_VECTOR)
    offset: Mapping[str, Any] | None = _f(_RAW)

    @property
    def offset_key(self) -> tuple[float, float, float]:
        """(dx [m], dy [m], dyaw [deg]) of the offset."""
        o = self.offset or {}
        return (o.get("dx_m", 0.0), o.get("dy_m", 0.0), o.get("dyaw_deg", 0.0))


@dataclass(frozen=True, kw_only=True)
class PortEntry(_Record):
    """One port of a search: where it is (z [m], α [deg], ``position_m`` [m] in the base
    frame, unit ``direction``), whether it is feasible and why not, its blocks and rank."""

    z_m: float | None = _f(_NUMBER)
    alpha_deg: float | None = _f(_NUMBER)
    position_m: tuple[float, ...] | None = _f(_VECTOR)
    direction: tuple[float, ...] | None = _f(_VECTOR)
    normal: tuple[float, ...] | None = _f(_VECTOR)
    feasible: bool | None = _f(_FLAG)
    reason: str | None = _f(_TEXT)
    metrics: MetricsBlock | None = _f(_one(MetricsBlock))
    errors: ErrorsBlock | None = _f(_one(ErrorsBlock))
    steps: int | None = _f(_COUNT)
    qp_fallbacks: int | None = _f(_COUNT)
    clearance: ClearanceBlock | None = _f(_one(ClearanceBlock))
    organs: OrgansBlock | None = _f(_one(OrgansBlock))
    warnings: tuple[str, ...] | None = _f(_TEXTS)
    postures_tried: int | None = _f(_COUNT)
    avoidance_steps: int | None = _f(_COUNT)
    extrapolated: bool | None = _f(_FLAG)
    fault: str | None = _f(_TEXT)
    resilience: ResilienceBlock | None = _f(_one(ResilienceBlock))
    rank: int | None = _f(_COUNT)
    base: BaseBlock | None = _f(_one(BaseBlock))
    rank_at_base: int | None = _f(_COUNT)

    @property
    def key(self) -> Key:
        """The canonical (z [m], α [deg]) key of the port."""
        return key(self.z_m, self.alpha_deg)  # type: ignore[arg-type]

    @property
    def pair(self) -> tuple[Key, tuple[float, float, float] | None]:
        """The port's key and its base's offset (None: a search of one base)."""
        return self.key, None if self.base is None else self.base.offset_key

    @property
    def F_star(self) -> float | None:
        """F* of the resilience block; None without one."""
        return None if self.resilience is None else self.resilience.F_star


@dataclass(frozen=True, kw_only=True)
class TableRow(_Record):
    """A row of the paper's Table I: the port that optimises ``name``, its metrics (with
    F*) and Δs."""

    name: str | None = _f(_TEXT)
    z_m: float | None = _f(_NUMBER)
    alpha_deg: float | None = _f(_NUMBER)
    metrics: MetricsBlock | None = _f(_one(MetricsBlock))
    deltas: tuple[float, ...] | None = _f(_VECTOR)


@dataclass(frozen=True, kw_only=True)
class RefinedEntry(_Record):
    """A port of the refined lattice (``refined.ports``): z [m], α [deg], F, F*."""

    z_m: float | None = _f(_NUMBER)
    alpha_deg: float | None = _f(_NUMBER)
    feasible: bool | None = _f(_FLAG)
    F: float | None = _f(_NUMBER)
    F_star: float | None = _f(_NUMBER)

    @property
    def key(self) -> Key:
        """The canonical (z [m], α [deg]) key of the port."""
        return key(self.z_m, self.alpha_deg)  # type: ignore[arg-type]


@dataclass(frozen=True, kw_only=True)
class RefinedBlock(_Record):
    """The ``--refine`` lattice: its steps [m], [deg] and the ports it scored."""

    z_step_m: float | None = _f(_NUMBER)
    alpha_step_deg: float | None = _f(_NUMBER)
    ports: tuple[RefinedEntry, ...] | None = _f(_many(RefinedEntry))


@dataclass(frozen=True, kw_only=True)
class StatsBlock(_Record):
    """The search's ``stats``: simulations, control steps, wall time [s], workers, the
    damping (λ_arm, λ_iges), ..."""

    simulations: int | None = _f(_COUNT)
    steps: int | None = _f(_COUNT)
    wall_s: float | None = _f(_NUMBER)
    workers: int | None = _f(_COUNT)
    backend: str | None = _f(_TEXT)
    reused: int | None = _f(_COUNT)
    skipped: int | None = _f(_COUNT)
    faults: int | None = _f(_COUNT)
    damping: tuple[float, ...] | None = _f(_VECTOR)
    no_resilient_reason: str | None = _f(_TEXT)


@dataclass(frozen=True, kw_only=True)
class SearchDocument(_Record):
    """A whole ``portopt.search/1`` document; ``scene`` and ``controller`` stay JSON."""

    schema: str | None = _f(_TEXT)
    software: str | None = _f(_TEXT)
    scene: Mapping[str, Any] | None = _f(_RAW)
    scene_hash: str | None = _f(_TEXT)
    controller: Mapping[str, Any] | None = _f(_RAW)
    resilience_enabled: bool | None = _f(_FLAG)
    cancelled: bool | None = _f(_FLAG)
    ports: tuple[PortEntry, ...] | None = _f(_many(PortEntry))
    best: PortEntry | None = _f(_one(PortEntry))
    best_plain: PortEntry | None = _f(_one(PortEntry))
    best_refined: PortEntry | None = _f(_one(PortEntry))
    refined: RefinedBlock | None = _f(_one(RefinedBlock))
    table: tuple[TableRow, ...] | None = _f(_many(TableRow))
    stats: StatsBlock | None = _f(_one(StatsBlock))
    bases: tuple[Mapping[str, Any], ...] | None = _f(_RAW)
    created: str | None = _f(_TEXT)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], where: str = "") -> SearchDocument:
        """The document ``d``; SearchDocumentError when it is not ``portopt.search/1``."""
        got = d.get("schema") if isinstance(d, Mapping) else type(d).__name__
        if got != SCHEMA:
            raise SearchDocumentError(
                f"{where or 'document'}: expected a {SCHEMA!r} document, got schema {got!r}"
            )
        return super().from_dict(d, where)

    @classmethod
    def from_json(cls, text: str | bytes) -> SearchDocument:
        """The document in JSON ``text`` (as ``portopt search --out`` writes it)."""
        return cls.from_dict(json.loads(text))

    def to_json(self) -> str:
        """The JSON text, byte for byte as ``portopt search --out`` writes it."""
        return json.dumps(self.to_dict(), indent=JSON_INDENT, allow_nan=False) + "\n"

    def entry(
        self, z_m: float, alpha_deg: float, base: tuple[float, float, float] | None = None
    ) -> PortEntry | None:
        """The port at (z [m], α [deg]): one of ``ports``, else the refined optimum
        ``best_refined`` (a lattice port kept whole only there); None if neither. In a
        search over robot bases, the pair from the base at offset ``base`` (dx [m], dy [m],
        dyaw [deg]); ``base`` None: the best-ranked pair at that port."""
        k = key(z_m, alpha_deg)
        hits = [
            p for p in self.ports or ()
            if p.key == k and (base is None or p.pair[1] == tuple(base))
        ]  # fmt: skip
        if hits:
            return min(hits, key=lambda p: p.rank if p.rank is not None else 1 << 62)
        r = self.best_refined
        if r is None or r.key != k:
            return None
        return r if base is None or r.pair[1] == tuple(base) else None

    def is_optimum(self, port: PortEntry) -> bool:
        """Whether ``port`` is the resilient optimum: ``best`` or ``best_refined`` (the
        same base too, in a search over bases)."""
        return any(
            b is not None and b.pair == port.pair for b in (self.best, self.best_refined)
        )


def as_search_document(doc: SearchDocument | Mapping[str, Any]) -> SearchDocument:
    """``doc`` as a :class:`SearchDocument` (a JSON mapping is read)."""
    return doc if isinstance(doc, SearchDocument) else SearchDocument.from_dict(doc)


def as_port_entry(port: PortEntry | Mapping[str, Any] | None) -> PortEntry | None:
    """``port`` as a :class:`PortEntry` (a JSON mapping is read); None stays None."""
    if port is None or isinstance(port, PortEntry):
        return port
    return PortEntry.from_dict(port)
