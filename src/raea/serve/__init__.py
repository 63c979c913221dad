"""Serving a policy to a robot: ``raea serve`` and ``raea client`` (openpi's websocket protocol).

- :mod:`raea.serve.wire`: openpi-client's msgpack-numpy format, decoded strictly (never pickle).
- :mod:`raea.serve.keymap`: the robot's observation keys -> the run's cameras, proprio and instruction.
- :mod:`raea.serve.session`: the served policy and one episode state per connection (paper §3.2).
- :mod:`raea.serve.server`: the asyncio websocket server (metadata, inference, errors, health, API key).
- :mod:`raea.serve.client`: a simulator episode driven through a server by openpi-client.
- :mod:`raea.serve.commands`: the ``raea serve`` and ``raea client`` commands.
"""
