"""The message-passing runtime: agents, their inboxes and synchronous rounds within a step.

Each control step the runtime hands every agent its :class:`~.terms.AgentView` (its own data,
:meth:`Agent.begin`), then runs the agents' phases: in each round of a phase every agent posts
its message (:meth:`Agent.message`) to its neighbours through the :class:`~.channel.Channel`,
the channel delivers what is due, and every agent updates from its inbox
(:meth:`Agent.update`). In Gauss-Seidel order the agents update colour after colour of a proper
colouring of the graph (:func:`greedy_colouring`), and each colour's new messages reach the
later colours in the same round (so it needs a channel without delay). Finally every agent
returns its joint accelerations (:meth:`Agent.action`).

Locality is by construction: an agent is built with its index, its neighbours and a handle on
its own inbox (:class:`~.channel.Inbox`), and is handed its own view each step; it never
gets the runtime, the channel, another agent or team-wide data.
"""

from __future__ import annotations

from abc import ABC, abstractmethod

import numpy as np

from qpbench.core.channel import Channel, ChannelSettings
from qpbench.model.terms import AgentView

JACOBI, GAUSS_SEIDEL = "jacobi", "gauss-seidel"
ORDERS = (JACOBI, GAUSS_SEIDEL)


class Agent(ABC):
    """One arm's computation. ``inbox`` (:class:`~.channel.Inbox`) holds the latest payload
    received from each neighbour. ``phases`` is the number of phases per step."""

    phases: int = 1

    def __init__(self, index: int, neighbours: tuple[int, ...], inbox) -> None:
        self.index = index
        self.neighbours = neighbours
        self.inbox = inbox

    @abstractmethod
    def begin(self, view: AgentView, step: int) -> None:
        """Take this step's view."""

    @abstractmethod
    def message(self, phase: int) -> np.ndarray:
        """The payload posted to every neighbour in a round of ``phase``."""

    @abstractmethod
    def update(self, phase: int) -> None:
        """Update from the inbox after a round of ``phase``."""

    @abstractmethod
    def action(self) -> np.ndarray:
        """This step's joint accelerations ``x_i`` (rad/s^2); called once, after the last round."""


def greedy_colouring(neighbours: list[tuple[int, ...]]) -> list[list[int]]:
    """A proper colouring (no two neighbours share a colour), greedy in index order: the arms of
    each colour, colour after colour."""
    colour = [-1] * len(neighbours)
    for i, nbrs in enumerate(neighbours):
        taken = {colour[k] for k in nbrs if colour[k] >= 0}
        c = 0
        while c in taken:
            c += 1
        colour[i] = c
    return [[i for i in range(len(colour)) if colour[i] == c] for c in range(max(colour, default=-1) + 1)]


class Network:
    """The agents of a team and the channel between them.

    ``rounds[p]`` is the number of rounds of phase ``p`` per step; ``order`` is ``jacobi`` or
    ``gauss-seidel``.
    """

    def __init__(
        self,
        agents: list[Agent],
        neighbours: list[tuple[int, ...]],
        channel: Channel,
        rounds: list[int],
        order: str = JACOBI,
    ) -> None:
        if order not in ORDERS:
            raise ValueError(f"order must be one of {list(ORDERS)}, got {order!r}")
        if order == GAUSS_SEIDEL and channel.settings.delay > 0:
            raise ValueError(
                "gauss-seidel order needs a channel without delay (channel.delay = 0): its later "
                "colours read the earlier colours' messages of the same round"
            )
        self.agents = agents
        self.channel = channel
        self.rounds = rounds
        self.order = order
        self.colours = greedy_colouring(neighbours) if order == GAUSS_SEIDEL else [list(range(len(agents)))]

    def step(self, step: int, views: list[AgentView]) -> list[np.ndarray]:
        """One control step: the views in, the rounds, the actions out."""
        agents, channel = self.agents, self.channel
        for agent, view in zip(agents, views):
            agent.begin(view, step)
        for phase, rounds in enumerate(self.rounds):
            for r in range(rounds):
                for agent in agents:
                    channel.post(step, r, agent.index, agent.message(phase), 2 * phase)
                channel.deliver(step, r, 2 * phase)
                if len(self.colours) == 1:
                    for agent in agents:
                        agent.update(phase)
                    continue
                for c, members in enumerate(self.colours):
                    for i in members:
                        agents[i].update(phase)
                    if c + 1 < len(self.colours):  # the later colours hear this colour at once
                        for i in members:
                            channel.post(step, r, i, agents[i].message(phase), 2 * phase + 1)
                        channel.deliver(step, r, 2 * phase + 1)
        return [agent.action() for agent in agents]


def make_channel(neighbours: list[tuple[int, ...]], settings: ChannelSettings) -> tuple[Channel, list]:
    """A channel over the graph and the inboxes it fills (one per arm)."""
    channel = Channel(neighbours, settings)
    return channel, channel.inboxes
