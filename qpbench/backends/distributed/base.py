"""What the distributed backends share: the agents built from the first QP's per-arm terms, the
channel settings (the problem's ``[communication]`` table, then the solver's ``channel``
setting), and one runtime step per solve."""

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
    problem's ``[communication]``), ``order`` (``jacobi`` or ``gauss-seidel``). After setup,
    ``settings["channel"]`` holds the resolved channel (so the results record what ran), and
    each solution's ``extras`` the messages posted and lost that step.
    """

    COMMON: dict[str, Any] = {"channel": {}, "order": JACOBI}

    @classmethod
    def iteration_budget(cls, n: int, settings) -> dict[str, Any]:
        """The budget is the channel's consensus ``rounds`` per step."""
        return {"channel": {**(settings.get("channel") or {}), "rounds": n}}

    def __init__(self, **settings: Any) -> None:
        super().__init__(**settings)
        self.settings = {**self.COMMON, **self.settings}
        self._given_channel = dict(self.settings["channel"] or {})
        ChannelSettings.from_tables(self._given_channel, where=f"{self.name}: setting channel")
        self.network: Network | None = None

    @classmethod
    def known_settings(cls) -> set[str]:
        return set(cls.DEFAULTS) | set(cls.COMMON)

    def setup(self, dims: Dimensions, qp: QPSnapshot | None = None) -> None:
        super().setup(dims, qp)
        self.network = None
        if qp is not None:
            self._build(qp)

    def _phase_rounds(self, rounds: int) -> list[int]:
        return [rounds]

    def _build(self, qp: QPSnapshot) -> None:
        terms = qp.structure.local
        problem_table = terms.communication
        self.channel_settings = ChannelSettings.from_tables(
            problem_table, self._given_channel, where=f"{self.name}: channel"
        )
        self.settings["channel"] = self.channel_settings.spec()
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
