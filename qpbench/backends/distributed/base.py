"""What the distributed backends share: the agents built from the first QP's per-arm terms, the
channel (the problem's ``[communication]``, given at construction in the run settings, under the
solver's ``channel`` setting), and one runtime step per solve."""

from __future__ import annotations

from typing import Any

import numpy as np

from qpbench.backends.base import FAILED, Backend, Dimensions, Solution
from qpbench.backends.distributed.runtime import JACOBI, Agent, Network, make_channel
from qpbench.core.channel import ChannelSettings
from qpbench.core.qp import QPSnapshot
from qpbench.model.terms import agent_view, neighbourhoods


class DistributedBackend(Backend):
    """A backend whose solve is one step of a :class:`~.runtime.Network` of agents.

    Settings: ``channel`` (a table of :data:`~.channel.CHANNEL_DEFAULTS` keys, over the
    problem's ``[communication]``, which it is created with: the run setting ``communication``,
    :class:`~qpbench.backends.base.RunSettings`), ``order`` (``jacobi`` or ``gauss-seidel``). From
    its creation, ``settings["channel"]`` holds the resolved channel (so the results record what
    ran), and each solution's ``extras`` the messages posted and lost that step. A QP whose
    problem has another ``[communication]`` than the one it was created with is a failed solve
    naming both (create it with ``communication=problem.communication``, as the harness does).
    """

    COMMON: dict[str, Any] = {"channel": {}, "order": JACOBI}

    @classmethod
    def iteration_budget(cls, n: int, settings) -> dict[str, Any]:
        """The budget is the channel's consensus ``rounds`` per step."""
        return {"channel": {**(settings.get("channel") or {}), "rounds": n}}

    def __init__(self, **settings: Any) -> None:
        super().__init__(**settings)
        given = dict({**self.COMMON, **self.settings}["channel"] or {})
        ChannelSettings.from_tables(given, where=f"{self.name}: setting channel")
        problem = self.run_settings.communication
        self.channel_settings = ChannelSettings.from_tables(
            None if problem is None else problem.spec(), given, where=f"{self.name}: channel"
        )
        self.settings = {**self.COMMON, **self.settings, "channel": self.channel_settings.spec()}
        self.network: Network | None = None

    @classmethod
    def known_settings(cls) -> set[str]:
        return set(cls.DEFAULTS) | set(cls.COMMON)

    def setup(self, dims: Dimensions, qp: QPSnapshot | None = None) -> None:
        super().setup(dims, qp)
        self.network = None
        if qp is not None and qp.structure is not None and qp.structure.local is not None:
            if not self.channel_mismatch(qp):
                self._build(qp)

    def channel_mismatch(self, qp: QPSnapshot) -> str:
        """Why the problem behind ``qp`` (its ``[communication]``, carried in the per-arm terms)
        is not the one this backend was created with, or "" when it is (or ``qp`` has no terms)."""
        if qp.structure is None or qp.structure.local is None:
            return ""
        theirs, ours = qp.structure.local.communication, self.run_settings.communication
        if (None if theirs is None else theirs.spec()) == (None if ours is None else ours.spec()):
            return ""
        return (
            f"{self.label}: the problem's [communication] is {None if theirs is None else theirs.spec()} but the "
            f"backend was created with {None if ours is None else ours.spec()}; create it with "
            "communication=problem.communication"
        )

    def _phase_rounds(self, rounds: int) -> list[int]:
        return [rounds]

    def _build(self, qp: QPSnapshot) -> None:
        terms = qp.structure.local
        self._hoods = neighbourhoods(terms.adjacency)
        neighbours = [h[0] for h in self._hoods]
        channel, inboxes = make_channel(neighbours, self.channel_settings)
        agents = [self._agent(i, neighbours[i], inboxes[i]) for i in range(len(neighbours))]
        self.network = Network(
            agents, neighbours, channel, self._phase_rounds(self.channel_settings.rounds), self.settings["order"]
        )
        self._step = 0

    def _agent(self, index: int, neighbours: tuple[int, ...], inbox: dict) -> Agent:
        raise NotImplementedError

    def views(self, qp: QPSnapshot) -> list:
        """Each arm's view of the snapshot (:func:`~.terms.agent_view`)."""
        st = qp.structure
        terms, off, q = st.local, st.offsets, qp.q
        return [agent_view(terms, J, q[off[i] : off[i + 1]], i, self._hoods[i]) for i, J in enumerate(st.jacobians)]

    def solve(self, qp: QPSnapshot, prepared=None) -> Solution:
        if qp.has_inequalities and not self.capabilities.inequalities:
            return Solution(
                None,
                FAILED,
                reason=f"{self.name} solves equality-constrained QPs only (per-arm bounds are not implemented yet)",
            )
        if qp.structure is None or qp.structure.local is None:
            return Solution(
                None,
                FAILED,
                reason=f"{self.name} needs the per-arm terms of the scheme's builder "
                "(QPSnapshot.structure.local); a QP without them cannot be distributed",
            )
        mismatch = self.channel_mismatch(qp)
        if mismatch:
            return Solution(None, FAILED, reason=mismatch)
        if self.network is None:
            self._build(qp)
        channel = self.network.channel
        posted, lost = channel.posted, channel.lost
        x = np.concatenate(self.network.step(self._step, self.views(qp)))
        self._step += 1
        return Solution(
            x,
            iterations=sum(self.network.rounds),
            extras={"messages": channel.posted - posted, "lost": channel.lost - lost},
        )
