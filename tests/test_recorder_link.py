"""The framed socket between a recording process and its writer process."""

from __future__ import annotations

import pickle
import socket
import struct

import pytest

from roller_rig.rig.recording.link import MAX_MESSAGE, Link


def _pair() -> tuple[Link, Link]:
    a, b = socket.socketpair()
    return Link(a), Link(b)


def test_messages_arrive_whole_and_in_order() -> None:
    a, b = _pair()
    batch = ("batch", 3, 0, [(1, 10**18 + i, (float(i), b"\x00\xff")) for i in range(2000)])
    a.send(("setup", 1))
    a.send(batch)
    a.send(("stop", 3))
    assert b.recv(1.0) == ("setup", 1)
    assert b.recv(1.0) == batch  # larger than one recv() of the socket buffer
    assert b.poll() == [("stop", 3)]
    assert b.recv(0.01) is None and b.poll() == []


def test_a_frame_split_across_sends_waits_for_its_rest() -> None:
    a, b = _pair()
    payload = pickle.dumps(("batch", 0, 0, [(1, 2, (3.0,))]))
    a.sock.sendall(struct.pack("<I", len(payload)) + payload[:4])
    assert b.recv(0.05) is None and b.poll() == []
    a.sock.sendall(payload[4:])
    assert b.recv(1.0) == ("batch", 0, 0, [(1, 2, (3.0,))])


def test_messages_sent_before_the_peer_closed_are_delivered_before_eof() -> None:
    a, b = _pair()
    a.send(("status", "failed", "write error"))
    a.send(("status", "failed", "again"))
    a.close()
    assert b.poll() == [("status", "failed", "write error"), ("status", "failed", "again")]
    with pytest.raises(EOFError):
        b.poll()
    with pytest.raises(EOFError):
        b.recv(0.1)


def test_a_corrupt_length_is_refused() -> None:
    a, b = _pair()
    a.sock.sendall(struct.pack("<I", MAX_MESSAGE + 1))
    with pytest.raises(EOFError, match="exceeds"):
        b.recv(1.0)
    with pytest.raises(OSError):
        b.close()
        a.send_bytes(bytes(1 << 22))  # the peer is gone: the sender sees it


def test_drain_reads_raw_bytes_until_the_peer_closes() -> None:
    """The writer's linger after a failure: it must swallow whole and partial messages
    alike (dropping parsed state mid-frame would desynchronise the framing)."""
    a, b = _pair()
    for i in range(50):
        a.send(("batch", 0, 0, 0, 0, [(1, i, (float(i),))] * 100))
    assert b.recv(1.0) is not None  # one message taken, the rest partly buffered
    assert b.drain(0.05) is False  # the peer is still there
    a.close()
    assert b.drain(1.0) is True
    with pytest.raises(EOFError):
        b.poll()
