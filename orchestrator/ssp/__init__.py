"""SSP (System Structure and Parameterization) in and out: parser, loader, writer.

- :mod:`.parser`: read and validate an ``.ssp`` (lxml + fmpy's SSP 1.0 schemas and reader);
- :mod:`.loader`: a follower's plant from an SSP (``plant = { ssp = ... }`` in a scenario);
- :mod:`.writer`: a scenario's plants as an SSP (``bipform ssp export``).
"""
