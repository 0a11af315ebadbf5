"""The association roles: the assignment a scan's association returns, the associator
interface and its registry.

An :class:`Associator` takes the :class:`~linesam.association.hypothesiser.Hypotheses` of one
scan against one prediction (individual distances, gates, joint distances) and returns an
:class:`Assignment`: per measurement the landmark it is paired with or -1, and which of the
unpaired ones start landmarks. Associators are registered by name (:func:`register`); every
list of methods (configuration validation, tests) is derived from the registry.
"""

from __future__ import annotations

import functools
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, ClassVar

import numpy as np
from numpy.typing import NDArray

if TYPE_CHECKING:
    from linesam.association.hypothesiser import Hypotheses


@functools.lru_cache(maxsize=4096)
def gate(probability: float, dof: int = 2) -> float:
    """Chi-square gate on a squared Mahalanobis distance: the ``probability`` quantile with
    ``dof`` degrees of freedom (cached: JCBB asks for one per hypothesis size)."""
    # scipy.special is imported here, not at the top: the registry of associators is imported
    # by configuration validation, which must not wait for scipy
    from scipy.special import gammaincinv

    return float(2.0 * gammaincinv(0.5 * dof, probability))


def inv2(S: NDArray) -> tuple[NDArray, NDArray]:
    """Inverse and determinant of stacked 2x2 matrices ``(..., 2, 2)`` (closed form)."""
    a, b, c, d = S[..., 0, 0], S[..., 0, 1], S[..., 1, 0], S[..., 1, 1]
    det = a * d - b * c
    with np.errstate(divide="ignore", invalid="ignore"):  # callers check det
        inv = np.stack([np.stack([d, -b], -1), np.stack([-c, a], -1)], -2) / det[..., None, None]
    return inv, det


def _frozen(a: NDArray, dtype) -> NDArray:
    out = np.array(a, dtype=dtype)
    out.setflags(write=False)
    return out


@dataclass(frozen=True, eq=False)
class Assignment:
    """What the association of one scan decided (immutable, validated on construction).

    ``landmark`` (M,): the landmark index paired with each measurement, -1 for none; no
    landmark is paired twice, and every pair is within the individual gate ``gate`` of
    ``d2``. ``new`` (M,): an unpaired measurement that starts a landmark (beyond the
    new-landmark gate of every landmark); an unpaired measurement that is not new is
    :attr:`dropped` (ambiguous: inside some gate but not paired). ``d2`` (M, L): the individual
    squared Mahalanobis distances the association used (masked pairs are infinite).
    ``held`` (with a tentative stage): per new measurement that confirmed a tentative landmark,
    that landmark's earlier detections, held back from every estimator until now
    (:class:`~linesam.association.clutter.Detection`; a smoother may add them as factors on
    their poses; a filter cannot, and ignores them); empty otherwise.
    """

    landmark: NDArray[np.int64]
    new: NDArray[np.bool_]
    d2: NDArray[np.float64]
    gate: float
    held: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        lm, new, d2 = (_frozen(self.landmark, np.int64), _frozen(self.new, bool),
                       _frozen(self.d2, float))
        object.__setattr__(self, "landmark", lm)
        object.__setattr__(self, "new", new)
        object.__setattr__(self, "d2", d2)
        m = len(lm)
        if new.shape != (m,) or d2.ndim != 2 or d2.shape[0] != m:
            raise ValueError(f"assignment shapes differ: landmark {lm.shape}, new {new.shape}, "
                             f"d2 {d2.shape}")
        paired = lm >= 0
        if np.any(lm >= d2.shape[1]) or np.any(lm < -1):
            raise ValueError(f"landmark index out of range [-1, {d2.shape[1]})")
        if len(np.unique(lm[paired])) != int(paired.sum()):
            raise ValueError("a landmark is paired with more than one measurement")
        if np.any(new & paired):
            raise ValueError("a paired measurement is flagged as a new landmark")
        rows = np.flatnonzero(paired)
        if np.any(~(d2[rows, lm[rows]] <= self.gate)):
            raise ValueError("a pair lies outside the individual gate")
        if any(not (0 <= i < m and new[i]) for i in self.held):
            raise ValueError("held detections of a measurement that starts no landmark")

    @property
    def pairs(self) -> list[tuple[int, int]]:
        """``(measurement, landmark)`` of every pair, in measurement order."""
        return [(int(i), int(self.landmark[i])) for i in np.flatnonzero(self.landmark >= 0)]

    @property
    def dropped(self) -> NDArray[np.bool_]:
        """Unpaired measurements that start no landmark (ambiguous, or held back)."""
        return (self.landmark < 0) & ~self.new

    @property
    def n_paired(self) -> int:
        return int((self.landmark >= 0).sum())


class Associator(ABC):
    """Chooses the pairs of a scan (:meth:`assign`); :meth:`associate` adds the decisions
    every method shares (new landmarks, ambiguity, births without an anchor)."""

    name: ClassVar[str]
    description: ClassVar[str]

    @abstractmethod
    def assign(self, hyp: Hypotheses) -> NDArray[np.int64]:
        """Per measurement the landmark paired with it or -1: one-to-one, each pair within
        ``hyp.ic_gate`` of ``hyp.d2``."""

    def associate(self, hyp: Hypotheses, reject_ambiguous: bool = False,
                  births: bool = True) -> Assignment:
        """The :class:`Assignment` of ``hyp``: :meth:`assign`'s pairs; an unpaired measurement
        beyond ``hyp.new_gate`` of every landmark is new (all are when there is no landmark,
        whatever ``births``).
        ``reject_ambiguous``: a measurement inside the individual gate of more than one
        landmark is left unpaired and is not new (dropped). ``births`` False: when no
        measurement is paired, none is new either (a scan with no anchor starts nothing)."""
        m, n = hyp.d2.shape
        if n == 0:
            return Assignment(np.full(m, -1), np.ones(m, dtype=bool), hyp.d2, hyp.ic_gate)
        landmark = np.asarray(self.assign(hyp), dtype=np.int64)
        new = (landmark < 0) & (hyp.d2.min(axis=1) > hyp.new_gate)
        if reject_ambiguous:
            landmark = np.where((hyp.d2 <= hyp.ic_gate).sum(axis=1) > 1, -1, landmark)
        if not births and not np.any(landmark >= 0):
            new[:] = False
        return Assignment(landmark, new, hyp.d2, hyp.ic_gate)


_REGISTRY: dict[str, type[Associator]] = {}


def register(cls: type[Associator]) -> type[Associator]:
    """Class decorator: make an associator available by its ``name``."""
    if cls.name in _REGISTRY:
        raise ValueError(f"associator {cls.name!r} is registered twice")
    _REGISTRY[cls.name] = cls
    return cls


def available() -> list[str]:
    """Names of the registered associators, sorted."""
    return sorted(_REGISTRY)


def associator(name: str) -> Associator:
    """A new instance of the associator registered as ``name``."""
    try:
        return _REGISTRY[name]()
    except KeyError:
        raise ValueError(f"unknown association method {name!r} (registered: "
                         f"{', '.join(available())})") from None
