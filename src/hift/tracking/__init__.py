"""Tracking: crops, the HiFT tracker (init/update), the backend contract and its eager backend,
the template and locator policies, the frame loop (``run.run_tracker``), peer trackers.

Nothing here imports ``hift.deploy`` or ``hift.factory``: trackers with the faster backends are
built by :func:`hift.build_tracker`, which sits above both.
"""
