"""The communication channel between the arms: delay, loss, quantisation, rounds per step.

A message is posted by arm ``i`` in round ``r`` of control step ``k`` to each of its neighbours
(one message per directed edge). The channel

- delays it by ``delay`` whole control steps: it reaches the inbox in round ``r`` of step
  ``k + delay``;
- loses it with probability ``loss`` (each directed edge drawn on its own, from
  ``default_rng([seed, k, r, phase])``, so a run is reproducible from the recorded seed); a
  receiver keeps the last message it got from that sender (hold);
- quantises every value it carries to a multiple of ``quantisation`` (``round(v / q) q``, in the
  units of the value: m, m/s, m/s^2; 0 for none).

``rounds`` is the number of synchronous rounds per control step. The settings come from a
problem's ``[communication]`` table and a solver's ``channel`` setting (the solver's keys win),
and are recorded with the results (the resolved problem and the solver's settings).
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import asdict, dataclass

import numpy as np

#: the keys of a channel table, with defaults
CHANNEL_DEFAULTS = {"delay": 0, "loss": 0.0, "quantisation": 0.0, "rounds": 1, "seed": 0}
#: The most rounds of messages per control step: more would stall every control step (the
#: built-in sweeps use up to 300).
MAX_ROUNDS = 1000


@dataclass(frozen=True)
class ChannelSettings:
    """``delay`` (control steps, >= 0), ``loss`` (probability per message, in [0, 1)),
    ``quantisation`` (step of the uniform quantiser, >= 0, 0 for none), ``rounds`` (per control
    step, >= 1), ``seed`` (of the loss draws)."""

    delay: int = 0
    loss: float = 0.0
    quantisation: float = 0.0
    rounds: int = 1
    seed: int = 0

    @classmethod
    def from_tables(cls, *tables: dict | None, where: str = "channel") -> ChannelSettings:
        """Merge tables left to right (later keys win) and validate; a bad key or value raises
        ``ValueError`` naming ``where`` and the field."""
        merged = dict(CHANNEL_DEFAULTS)
        for table in tables:
            if not table:
                continue
            unknown = sorted(set(table) - set(CHANNEL_DEFAULTS))
            if unknown:
                raise ValueError(f"{where}.{unknown[0]}: unknown key; known keys: {sorted(CHANNEL_DEFAULTS)}")
            merged.update(table)
        for key in ("delay", "rounds", "seed"):
            value = merged[key]
            if isinstance(value, bool) or not isinstance(value, int):
                raise ValueError(f"{where}.{key}: must be an integer, got {value!r}")
        for key in ("loss", "quantisation"):
            value = merged[key]
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value):
                raise ValueError(f"{where}.{key}: must be a finite number, got {value!r}")
        if merged["delay"] < 0:
            raise ValueError(f"{where}.delay: must be >= 0 control steps, got {merged['delay']!r}")
        if not 1 <= merged["rounds"] <= MAX_ROUNDS:
            raise ValueError(
                f"{where}.rounds: must be >= 1 and at most {MAX_ROUNDS} (rounds of messages per control step), "
                f"got {merged['rounds']!r}"
            )
        if not 0.0 <= merged["loss"] < 1.0:
            raise ValueError(f"{where}.loss: must be a probability in [0, 1), got {merged['loss']!r}")
        if merged["quantisation"] < 0:
            raise ValueError(f"{where}.quantisation: must be >= 0, got {merged['quantisation']!r}")
        return cls(
            int(merged["delay"]),
            float(merged["loss"]),
            float(merged["quantisation"]),
            int(merged["rounds"]),
            int(merged["seed"]),
        )

    def spec(self) -> dict:
        return asdict(self)


class Inbox:
    """One arm's inbox: the latest payload received from each neighbour, kept in one array per
    payload shape (``rows(F)``: ``(deg, F, m)``, neighbours in order) with a mask of the
    neighbours heard from (``heard(F)``)."""

    def __init__(self, neighbours: tuple[int, ...]) -> None:
        self.neighbours = neighbours
        self._slot = {k: j for j, k in enumerate(neighbours)}
        self._rows: dict[int, np.ndarray] = {}
        self._heard: dict[int, np.ndarray] = {}

    def put(self, sender: int, payload: np.ndarray) -> None:
        F = payload.shape[0]
        rows = self._rows.get(F)
        if rows is None:
            rows = self._rows[F] = np.zeros((len(self.neighbours), F, payload.shape[1]))
            self._heard[F] = np.zeros(len(self.neighbours), dtype=np.bool_)
        j = self._slot[sender]
        rows[j] = payload
        self._heard[F][j] = True

    def rows(self, F: int, m: int) -> np.ndarray:
        if F not in self._rows:
            self._rows[F] = np.zeros((len(self.neighbours), F, m))
            self._heard[F] = np.zeros(len(self.neighbours), dtype=np.bool_)
        return self._rows[F]

    def heard(self, F: int) -> np.ndarray:
        return self._heard[F]

    def get(self, sender: int, F: int, default=None):
        """The latest ``F``-row payload from ``sender``, or ``default``."""
        if F not in self._rows or not self._heard[F][self._slot[sender]]:
            return default
        return self._rows[F][self._slot[sender]]


class Channel:
    """Carries messages along the directed edges of the graph (see the module docstring).

    ``inboxes[i]`` is arm ``i``'s :class:`Inbox`: the latest payload received from each
    neighbour. Counters: ``posted``, ``delivered``, ``lost`` (messages, one per directed
    edge)."""

    def __init__(self, neighbours: list[tuple[int, ...]], settings: ChannelSettings) -> None:
        self.neighbours = neighbours
        self.settings = settings
        self.inboxes = [Inbox(nbrs) for nbrs in neighbours]
        self._pending: dict[tuple[int, int, int], list[tuple[int, int, np.ndarray]]] = defaultdict(list)
        self.posted = self.delivered = self.lost = 0

    def post(self, step: int, round_: int, sender: int, payload: np.ndarray, phase: int = 0) -> None:
        """Send ``payload`` from ``sender`` to each neighbour (see :meth:`deliver`)."""
        st = self.settings
        receivers = self.neighbours[sender]
        self.posted += len(receivers)
        if st.quantisation > 0:
            payload = np.round(payload / st.quantisation) * st.quantisation
        elif st.delay > 0:
            payload = payload.copy()  # (delivered now, it is copied into the inboxes at once)
        if st.loss > 0:
            draws = np.random.default_rng([st.seed, step, round_, phase, sender]).random(len(receivers))
            kept = [k for k, u in zip(receivers, draws) if u >= st.loss]
            self.lost += len(receivers) - len(kept)
        else:
            kept = receivers
        slot = self._pending[(step + st.delay, round_, phase)]
        for k in kept:
            slot.append((sender, k, payload))

    def deliver(self, step: int, round_: int, phase: int = 0) -> None:
        """Put every message due in round ``round_`` (and ``phase``) of step ``step`` into the
        receivers' inboxes."""
        due = self._pending.pop((step, round_, phase), None)
        if not due:
            return
        for sender, receiver, payload in due:
            self.inboxes[receiver].put(sender, payload)
        self.delivered += len(due)
