"""The default configuration files and the DBC, installed as package data.

Every command reads its defaults from here (``roller_rig.rig.config.CONFIG_DIR``); a
deployment passes its own files with ``--config`` (docs/daemon.md).
"""
