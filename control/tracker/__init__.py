"""The optical tracker: one Protocol (``control.tracker.protocol.Tracker``) and its backends.

The twin's Polaris emulation (``sim/polaris.py``), the OpenIGTLink client
(``control/tracker/openigtlink.py``) and the NDI Polaris Vega backend
(``control/tracker/ndi.py``) all satisfy the same Protocol (docs/trackers.md).
"""
