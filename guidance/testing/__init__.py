"""Test doubles, kept out of the production packages: nothing under ``guidance.service``,
``sim_bridge`` or ``tools`` imports this package (a test checks it), except the ``loop`` benchmark.

- ``fakeap.MiniAutopilot``: a minimal MAVLink autopilot peer over a real socket (the tests of the
  link and the service, and fts-bench's ``loop`` suite, which needs a peer it can drive sample by
  sample: that is why it lives in the package and not under ``tests/``). It can refuse modes and
  arming and fall silent, on demand.
- ``fakelink.FakeLink``: an honest in-memory ``Link`` (tests).
- ``memorybus.MemoryBus`` / ``MemoryHub``: an in-memory ``Bus`` (tests).
"""
