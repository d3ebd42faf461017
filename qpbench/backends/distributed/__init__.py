"""Distributed solvers of scheme (10): each arm computes from its own state and its neighbours'
messages (docs/scheme.md, "The per-arm (distributed) form").

- :mod:`.terms`: the agent view, arm ``i``'s local data, cut out of the builder's per-arm terms;
- :mod:`.channel`: the communication channel (delay, loss, quantisation, rounds per step);
- :mod:`.runtime`: the message-passing runtime (agents, inboxes, synchronous rounds, colouring);
- :mod:`.best_response`: the ``best-response`` backend (per-arm QPs, Jacobi or Gauss-Seidel);
- :mod:`.neural`: ``distributed-ntznn`` / ``distributed-znn`` (block-Jacobi form of model (14));
- :mod:`.theory`: the iteration factors each graph predicts, and the condition they rely on.
"""
