"""The live link to robots: the Zenoh bridge, the control lease, the live stream, the topology, the model push.

Everything here speaks to agents over Zenoh with :mod:`robot_agent.protocol` (and
:mod:`robot_agent.model_wire` for model pushes); the routes and :mod:`server.services` use it.
"""
