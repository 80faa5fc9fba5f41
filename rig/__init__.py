"""The roller-rig operator package: loop, safety, operator interface, logging, CLI."""
