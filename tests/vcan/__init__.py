"""Tests on a real SocketCAN vcan interface (marker ``vcan``); see docs/vcan.md."""
