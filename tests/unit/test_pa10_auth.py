"""PA-10 bridge protocol v2 authentication, pure: keys and key files, tags, replay windows, links."""

from __future__ import annotations

import logging
import os
import stat
from pathlib import Path

import pytest

from depthservo.hal.drivers import pa10_auth as pa
from depthservo.hal.drivers import pa10_protocol as pp
from depthservo.hal.errors import ConfigError
from tests.pa10_peer import KEY


def test_replay_window_accepts_once_reorders_and_bounds_the_jump_ahead() -> None:
    w = pa.ReplayWindow(size=8, ahead=100)

    def offer(seq: int) -> str:
        verdict = w.check(seq)
        if verdict == "ok":
            w.accept(seq)
        return verdict

    assert offer(10) == "ok"
    assert offer(10) == "replayed"  # duplicate
    assert offer(9) == "ok" and offer(9) == "replayed"  # reordered once, then a replay
    assert offer(12) == "ok" and offer(11) == "ok"
    assert offer(3) == "too_old"  # beyond the window behind
    assert offer(12 + 101) == "too_far" and w.newest == 12  # a jump ahead is refused, nothing moves
    assert offer(12 + 100) == "ok"
    # serial-number arithmetic across the wrap
    w2 = pa.ReplayWindow(size=8, ahead=100)
    w2.accept(pp.SEQ_MOD - 2)
    assert w2.check(3) == "ok" and w2.check(pp.SEQ_MOD - 2) == "replayed"
    assert w2.check((pp.SEQ_MOD - 2 + 2**31 - 1) % pp.SEQ_MOD) == "too_far"


def test_keys_differ_per_session_and_direction_of_use() -> None:
    n1, n2, n3 = pa.new_nonce(), pa.new_nonce(), pa.new_nonce()
    k12, k13 = pa.session_key(KEY, n1, n2), pa.session_key(KEY, n1, n3)
    assert len({k12, k13, pa.handshake_key(KEY), pa.refusal_key(KEY, n1), pa.session_key(b"", n1, n2)}) == 5
    # a datagram of one session does not verify in another (replay across sessions, restarts)
    dgram = pp.encode(pp.Heartbeat(), 7, key=k12)
    assert pp.decode(dgram, k12).seq == 7
    with pytest.raises(pa.AuthenticationError):
        pp.decode(dgram, k13)
    # the link id is signed: relabelling a client datagram as the server's breaks the tag
    raw = bytearray(dgram)
    raw[-pp.TRAILER_SIZE] = int(pa.Link.SERVER)
    with pytest.raises(pa.AuthenticationError):
        pp.decode(bytes(raw), k12)
    # every byte is covered (the CRC catches most flips; the tag catches the rest, e.g. a CRC fixed up)
    for i in range(len(dgram)):
        flipped = bytearray(dgram)
        flipped[i] ^= 0x01
        with pytest.raises(pp.ProtocolError):
            pp.decode(bytes(flipped), k12)


def test_key_files(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    path = pa.write_new_key(tmp_path / "bridge.key")
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    key = pa.read_key(path)
    assert len(key) == pa.KEY_SIZE and pa.read_key(path) == key
    with pytest.raises(ConfigError, match="exists already"):
        pa.write_new_key(path)
    assert pa.write_new_key(tmp_path / "other.key").read_text() != path.read_text()  # random
    with pytest.raises(ConfigError, match="cannot read"):
        pa.read_key(tmp_path / "missing.key")
    (tmp_path / "text.key").write_text("not a key\n")
    with pytest.raises(ConfigError, match="hexadecimal"):
        pa.read_key(tmp_path / "text.key")
    (tmp_path / "short.key").write_text("00ff\n")
    with pytest.raises(ConfigError, match="2 bytes"):
        pa.read_key(tmp_path / "short.key")
    (tmp_path / "big.key").write_bytes(b"0" * 5000)
    with pytest.raises(ConfigError, match="4 KiB"):
        pa.read_key(tmp_path / "big.key")
    (tmp_path / "binary.key").write_bytes(os.urandom(64) + b"\xff")
    with pytest.raises(ConfigError):
        pa.read_key(tmp_path / "binary.key")
    open_key = tmp_path / "open.key"
    open_key.write_text(KEY.hex())
    open_key.chmod(0o644)
    with caplog.at_level(logging.WARNING):
        assert pa.read_key(open_key) == KEY
    assert "chmod 600" in caplog.text
