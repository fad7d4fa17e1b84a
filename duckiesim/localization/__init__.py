"""Localization: the interface (base), the registry of localizers, the localizers (ekf_icp,
amcl) and what they are built from (ekf, registration, global_search, recovery, settings).

Nothing in this package imports the simulator, a viewer or a plotting library
(tests/test_layering.py checks it): a localizer sees only what a robot would.
"""
