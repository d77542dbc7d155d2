"""The example scenarios shipped with bipform (``bipform.specs``): the paper's example for
both laws, the printed gains, the across-hosts layout, the third-party case; the scenario JSON
Schema, the wire-protocol and log-format specifications and the Zenoh config examples."""
