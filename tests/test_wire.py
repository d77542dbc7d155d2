"""Wire protocol v2 (bipform.agents.peer.wire) and key expressions (bipform.agents.peer.keys)."""

from __future__ import annotations

import hashlib
import hmac
import os
import struct

import numpy as np
import pytest
from bipform.agents.peer import wire
from bipform.agents.peer.keyring import RunKeyRing
from bipform.agents.peer.keys import RunKeys, validate_run_id
from bipform.agents.peer.wire import (
    FLAG_REPEAT,
    HEADER_SIZE,
    MAGIC,
    TAG_SIZE,
    VERSION,
    Kind,
    Signer,
    Verifier,
    check_version,
    peek_version,
    run_tag,
    secret_from_hex,
)

from bipform.errors import ProtocolError

SECRET = bytes(range(32))
RUN = "run-1"


class _Ring(RunKeyRing):
    """Every channel derived from the secret (the join key too), every message for node 2
    (the receiver the tests verify as) unless ``to`` says otherwise."""

    def key(self, channel: str) -> bytes | None:
        return super().key("join-of-the-tests" if channel == "join" else channel)

    def receivers(self, kind: int, sender: int, subject: int) -> tuple[int, ...]:
        return (2,)


def ring(secret: bytes = SECRET, run: str = RUN) -> RunKeyRing:
    return _Ring(secret, run)


@pytest.fixture
def pair() -> tuple[Signer, Verifier]:
    return Signer(ring(), RUN), Verifier(ring(), RUN, me=2, role="agent 2")


def eta(signer: Signer, k: int, values=(1.0, -2.5, 3e-300, 0.1), sender: int = 1, flags: int = 0):
    return signer.floats(Kind.ETA, sender, sender, k, np.array(values), flags=flags)


def check(v: Verifier, data: bytes, **kw):
    opts = dict(kinds=Kind.ETA, sender=1, subject=1, n_floats=4)
    opts.update(kw)
    return v.verify(data, **opts)


# -- layout -----------------------------------------------------------------------------------
def test_layout_byte_by_byte() -> None:
    r = RunKeyRing(SECRET, RUN, out={3: (1, 5)})
    s = Signer(r, RUN)
    vals = np.array([1.5, -0.25])
    data = s.floats(Kind.ETA, 3, 3, 258, vals)
    assert HEADER_SIZE == 36 and TAG_SIZE == 32 and wire.ENTRY_SIZE == 36
    assert len(data) == 36 + 16 + 2 * 36  # one MAC entry per out-neighbour of 3
    assert data[0:4] == MAGIC == b"BIPF"
    assert data[4] == VERSION == 2
    assert data[5] == Kind.ETA == 1
    assert struct.unpack_from("<H", data, 6) == (0,)
    assert struct.unpack_from("<II", data, 8) == (3, 3)
    assert struct.unpack_from("<Q", data, 16) == (258,)
    assert data[24:32] == run_tag(RUN)
    assert struct.unpack_from("<I", data, 32) == (16,)
    assert data[36:52] == vals.astype("<f8").tobytes()
    for n, i in enumerate((1, 5)):
        entry = data[52 + 36 * n : 52 + 36 * (n + 1)]
        assert struct.unpack_from("<I", entry) == (i,)
        key = wire.hkdf_sha256(SECRET, f"bipform/v2/{RUN}/link/3->{i}".encode())
        assert entry[4:] == hmac.new(key, data[:52], hashlib.sha256).digest()
    assert run_tag(RUN) == hashlib.sha256(RUN.encode()).digest()[:8]


def test_round_trip_floats_bit_exact(pair) -> None:
    s, v = pair
    vals = np.array([np.pi, -0.0, 5e-324, 1.7976931348623157e308])
    msg = check(v, s.floats(Kind.ETA, 1, 1, 7, vals))
    assert msg is not None
    assert (msg.kind, msg.sender, msg.subject, msg.k, msg.flags) == (Kind.ETA, 1, 1, 7, 0)
    assert msg.values.tobytes() == vals.tobytes()  # bit for bit, including -0.0
    assert v.counts() == {"accepted": 1, "repeats": 0, "rejected": {}}


def test_round_trip_concatenates_and_skips_none(pair) -> None:
    s, v = pair
    data = s.floats(Kind.U, 1, 1, 0, np.array([1.0, 2.0]), np.array([3.0]), None)
    msg = v.verify(data, kinds=Kind.U, sender=1, subject=1, n_floats=3)
    assert msg is not None and msg.values.tolist() == [1.0, 2.0, 3.0]


def test_empty_payload_meas(pair) -> None:
    s, v = pair
    msg = v.verify(
        s.floats(Kind.MEAS, 0, 4, 0, None),
        kinds=Kind.MEAS,
        sender=0,
        subject=4,
        n_floats=lambda k: 0 if k == 0 else 2,
    )
    assert msg is not None and msg.values.size == 0


def test_round_trip_json(pair) -> None:
    s, v = pair
    data = s.json(Kind.CONFIG, 0, 5, 0, {"config": {"i": 5, "x": [1.0, 2.0]}})
    msg = v.verify(data, kinds=Kind.CONFIG, sender=0, subject=5)
    assert msg is not None and msg.obj == {"config": {"i": 5, "x": [1.0, 2.0]}}


# -- every rejection reason -------------------------------------------------------------------
def test_bad_mac_wrong_secret(pair) -> None:
    _, v = pair
    forged = Signer(ring(b"x" * 32), RUN)
    assert check(v, eta(forged, 0)) is None
    assert v.rejected == {"bad_mac": 1}


def test_tamper_any_single_byte_is_rejected(pair) -> None:
    s, _ = pair
    data = eta(s, 3)
    for pos in range(len(data)):
        v = Verifier(ring(), RUN, me=2)
        bad = bytearray(data)
        bad[pos] ^= 0x01
        assert check(v, bytes(bad)) is None, pos
        assert sum(v.rejected.values()) == 1 and v.accepted == 0

    # the reason names the field that changed
    def reason(pos: int) -> str:
        v = Verifier(ring(), RUN, me=2)
        bad = bytearray(data)
        bad[pos] ^= 0x01
        check(v, bytes(bad))
        return next(iter(v.rejected))

    assert reason(0) == "malformed"  # magic
    assert reason(4) == "version"
    assert reason(24) == "foreign_run"
    assert reason(32) == "malformed"  # length field
    assert reason(40) == "bad_mac"  # payload
    assert reason(len(data) - 1) == "bad_mac"  # tag
    assert reason(8) == "bad_mac"  # sender: covered by the MAC


def test_foreign_run(pair) -> None:
    _, v = pair
    other = Signer(ring(run="run-2"), "run-2")
    assert check(v, eta(other, 0)) is None
    assert v.rejected == {"foreign_run": 1}


def test_wrong_version_counted_and_strict(pair) -> None:
    s, v = pair
    data = s.encode(Kind.JOIN, 2, 2, 0, b"{}", version=1)
    assert v.verify(data, kinds=Kind.JOIN, sender=2, subject=2) is None
    assert v.rejected == {"version": 1}
    with pytest.raises(ProtocolError, match=r"agent 7 speaks .* version 1; this agent 2 .* 2"):
        v.verify(data, kinds=Kind.JOIN, strict_version="agent 7")
    assert peek_version(data) == 1 and peek_version(b"nope") is None
    with pytest.raises(ProtocolError, match="orchestrator speaks bipform wire protocol version 1"):
        check_version(data, peer="orchestrator", me="agent 3")
    check_version(eta(s, 0), peer="orchestrator", me="agent 3")  # same version: fine


def test_wrong_sender_and_subject(pair) -> None:
    s, v = pair
    assert check(v, eta(s, 0, sender=4)) is None  # agent 4's state on agent 1's key
    meas_for_3 = s.floats(Kind.MEAS, 0, 3, 0, np.zeros(4))
    assert v.verify(meas_for_3, kinds=Kind.MEAS, sender=0, subject=5) is None  # replayed key
    assert v.rejected == {"wrong_sender": 2}


def test_wrong_kind(pair) -> None:
    s, v = pair
    assert check(v, s.floats(Kind.U, 1, 1, 0, np.zeros(4))) is None
    assert v.rejected == {"wrong_kind": 1}


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_payload_is_malformed(pair, bad) -> None:
    s, v = pair
    assert check(v, eta(s, 0, values=(1.0, bad, 0.0, 0.0))) is None
    assert v.rejected == {"malformed": 1}


def test_malformed_lengths(pair) -> None:
    s, v = pair
    good = eta(s, 0)
    assert check(v, good[:20]) is None  # truncated header
    assert check(v, good[:-1]) is None  # truncated tag: length disagrees
    assert check(v, eta(s, 0, values=(1.0, 2.0))) is None  # wrong number of floats
    odd = s.encode(Kind.ETA, 1, 1, 0, b"\x00" * 12)  # not a multiple of 8
    assert check(v, odd, n_floats=None) is None
    flags = s.encode(Kind.ETA, 1, 1, 0, b"\x00" * 32, flags=0x8000)
    assert check(v, flags) is None
    not_object = s.encode(Kind.CONTROL, 0, 0, 1, b"[1, 2]")
    assert v.verify(not_object, kinds=Kind.CONTROL) is None
    nan_json = s.encode(Kind.CONTROL, 0, 0, 2, b'{"x": NaN}')
    assert v.verify(nan_json, kinds=Kind.CONTROL) is None
    assert v.rejected == {"malformed": 7} and v.accepted == 0


def test_stale_duplicate_future(pair) -> None:
    s, v = pair
    assert check(v, eta(s, 5), min_k=5, max_k=7) is not None
    assert check(v, eta(s, 5), min_k=5, max_k=7) is None  # duplicate
    assert check(v, eta(s, 4), min_k=4, max_k=7) is None  # older than the stream's last
    assert check(v, eta(s, 3), min_k=5, max_k=7) is None  # older than the window
    assert check(v, eta(s, 9), min_k=5, max_k=7) is None  # beyond the window
    assert check(v, eta(s, 6), min_k=5, max_k=7) is not None
    assert v.rejected == {"duplicate": 1, "stale": 2, "future": 1}
    assert v.accepted == 2


def test_streams_are_independent(pair) -> None:
    s, v = pair
    assert check(v, eta(s, 0)) is not None
    assert v.verify(eta(s, 0, sender=2), kinds=Kind.ETA, sender=2, subject=2) is not None


def test_repeat_flag_counts_repeats_not_rejections(pair) -> None:
    s, v = pair
    assert check(v, eta(s, 0, flags=FLAG_REPEAT)) is not None  # the first copy is used
    assert check(v, eta(s, 0, flags=FLAG_REPEAT)) is None
    assert check(v, eta(s, 0, flags=FLAG_REPEAT), min_k=1) is None
    assert v.counts() == {"accepted": 1, "repeats": 2, "rejected": {}}
    assert check(v, eta(s, 0)) is None  # without the flag a duplicate is a rejection
    assert v.rejected == {"duplicate": 1}


def test_forget_resets_a_stream(pair) -> None:
    s, v = pair
    join = s.json(Kind.JOIN, 2, 2, 0, {"agent": 2})
    assert v.verify(join, kinds=Kind.JOIN, sender=2, subject=2) is not None
    v.forget(Kind.JOIN, 2, 2)
    assert v.verify(join, kinds=Kind.JOIN, sender=2, subject=2) is not None


# -- secrets and keys -------------------------------------------------------------------------
# -- the step path: FloatEncoder / FloatStream ------------------------------------------------
@pytest.fixture(params=["native", "python"])
def step_path(request, monkeypatch) -> str:
    """FloatEncoder / FloatStream built with the compiled step path, and without it."""
    if request.param == "python":
        monkeypatch.setattr(wire, "_NATIVE", None)
    elif wire._NATIVE is None:
        pytest.skip("agents/peer/_wirefast.c is not built here (or BIPFORM_NATIVE_WIRE=0)")
    return request.param


@pytest.mark.skipif(
    os.environ.get("BIPFORM_NATIVE_WIRE") == "0", reason="compiled step path turned off"
)
def test_native_step_path_is_built() -> None:
    """The install builds agents/peer/_wirefast.c (setup.py): the runs and the tests use it."""
    assert wire.NATIVE and wire._NATIVE is not None
    assert Signer(ring(), RUN).float_stream(Kind.ETA, 1, 1, 4)._seal is not None


@pytest.mark.skipif(wire._NATIVE is None, reason="agents/peer/_wirefast.c is not built here")
def test_native_hmac_equals_hmac_sha256() -> None:
    """The C HMAC (key states computed once) is RFC 2104 HMAC-SHA256, keys longer than a
    block included."""
    rng = np.random.default_rng(5)
    for key_len in (0, 1, 16, 32, 63, 64, 65, 200):
        key = rng.bytes(key_len)
        for msg_len in (0, 1, 55, 56, 63, 64, 65, 68, 100, 119, 120, 1000):
            msg = rng.bytes(msg_len)
            want = hmac.new(key, msg, hashlib.sha256).digest()
            assert wire._NATIVE.hmac_sha256(key, msg) == want, (key_len, msg_len)


@pytest.mark.skipif(wire._NATIVE is None, reason="agents/peer/_wirefast.c is not built here")
def test_native_sealer_hands_unusual_input_to_python() -> None:
    """Sealer.seal answers None (the Python path builds the message or raises) for what it
    does not take: other dtypes, strided arrays, the wrong count, k outside u64."""
    s = Signer(ring(), RUN)
    enc = s.float_stream(Kind.ETA, 1, 1, 4)
    seal = enc._seal
    x = np.array([1.0, -0.0, 2.5, 1e-310])
    assert seal(3, x) == s.floats(Kind.ETA, 1, 1, 3, x)
    assert seal(3, x[:2], None, x[2:]) == s.floats(Kind.ETA, 1, 1, 3, x)
    assert seal(3, np.arange(4)) is None  # int64
    assert seal(3, x.astype(np.float32)) is None
    assert seal(3, np.arange(8.0)[::2]) is None  # not contiguous
    assert seal(3, x[:3]) is None and seal(3, x, x[:1]) is None and seal(3) is None
    assert seal(-1, x) is None and seal(2**64, x) is None
    assert seal(2**64 - 1, x) == s.floats(Kind.ETA, 1, 1, 2**64 - 1, x)
    with pytest.raises(ValueError, match="ETA message of 1: expected 4 values, got 3"):
        enc.encode(1, x[:3])
    with pytest.raises(struct.error):
        enc.encode(-1, x)


def test_float_encoder_bytes_equal_signer_floats(step_path) -> None:
    s = Signer(ring(), RUN)
    rng = np.random.default_rng(3)
    enc = s.float_stream(Kind.U, 4, 4, 2 + 4 + 3)
    for k in (0, 1, 2**40 + 7):
        u, e, x = rng.normal(size=2), rng.normal(size=4), rng.normal(size=3)
        assert enc.encode(k, u, e, x) == s.floats(Kind.U, 4, 4, k, u, e, x)
        assert enc.encode(k, u, e, None, x) == s.floats(Kind.U, 4, 4, k, u, e, x)
    ints = np.arange(4)  # not float64: converted, as Signer.floats does
    assert s.float_stream(Kind.ETA, 1, 1, 4).encode(5, ints) == eta(s, 5, ints.astype(float))
    with pytest.raises(ValueError, match="U message of 4: expected 9 values, got 6"):
        enc.encode(1, u, e)


def _mutations(signer: Signer) -> list[bytes]:
    """Messages on the ETA stream of agent 1 (4 floats): good ones and every kind of bad."""
    good = eta(signer, 5)
    out = [good, eta(signer, 4), eta(signer, 6), eta(signer, 9), eta(signer, 5)]
    out += [eta(signer, 7, flags=FLAG_REPEAT), eta(signer, 7), eta(signer, 7, flags=FLAG_REPEAT)]
    out += [eta(signer, 8, (1.0, np.nan, 0.0, 0.0)), eta(signer, 8, (np.inf, 0, 0, 0))]
    out += [eta(signer, 8, (0.0, 0.0, 0.0, -np.inf)), eta(signer, 8, (-0.0, 1e308, -1e308, 5))]
    out += [eta(signer, 8, (1.0, 2.0)), eta(signer, 8, sender=2)]
    out += [
        signer.floats(Kind.U, 1, 1, 8, np.zeros(4)),
        Signer(ring(b"y" * 32), RUN).floats(Kind.ETA, 1, 1, 8, np.zeros(4)),
    ]
    out += [Signer(ring(run="run-2"), "run-2").floats(Kind.ETA, 1, 1, 8, np.zeros(4))]
    out += [good[:-1], good + b"x", b"", good[:40]]
    for pos in (0, 4, 5, 6, 8, 12, 16, 24, 32, 36, 60, len(good) - 1):
        bad = bytearray(eta(signer, 10))
        bad[pos] ^= 0x01
        out.append(bytes(bad))
    out.append(eta(signer, 10))
    return out


@pytest.mark.parametrize("window", [(None, None), (5, 7), (6, 6), (0, 100)])
def test_float_stream_verdicts_equal_verifier(window, step_path) -> None:
    """FloatStream takes shortcuts; its verdicts, values and counts must be verify()'s."""
    signer = Signer(ring(), RUN)
    slow, fast = Verifier(ring(), RUN, me=2), Verifier(ring(), RUN, me=2)
    stream = fast.float_stream(Kind.ETA, 1, 1, 4)
    assert (stream._check is not None) == (step_path == "native")
    lo, hi = window
    for n, data in enumerate(_mutations(signer)):
        msg = slow.verify(data, kinds=Kind.ETA, sender=1, subject=1, min_k=lo, max_k=hi, n_floats=4)
        got = stream.verify(data, lo, hi)
        assert (msg is None) == (got is None), n
        assert slow.last_reason == fast.last_reason, n
        if msg is not None:
            assert got is not None
            assert got[0] == msg.k
            assert np.array_equal(got[1], msg.values) and got[1].dtype == np.float64
        assert slow.counts() == fast.counts(), n
    reasons = set(fast.counts()["rejected"])
    assert {"bad_mac", "malformed", "foreign_run", "wrong_kind", "wrong_sender"} <= reasons
    assert "version" in reasons
    if window == (5, 7):
        assert {"future", "stale", "duplicate"} <= reasons


def test_float_stream_other_sizes_take_verify(step_path) -> None:
    """A stream whose size depends on k (law 50's MEAS: empty at k = 0) defers to verify."""
    s, v = Signer(ring(), RUN), Verifier(ring(), RUN, me=2)
    stream = v.float_stream(Kind.MEAS, 0, 3, 2, n_floats=lambda k: 0 if k == 0 else 2)
    k0, vals0 = stream.verify(s.floats(Kind.MEAS, 0, 3, 0), 0, 1)
    assert k0 == 0 and vals0.size == 0
    k1, vals1 = stream.verify(s.floats(Kind.MEAS, 0, 3, 1, np.array([1.0, 2.0])), 1, 2)
    assert k1 == 1 and vals1.tolist() == [1.0, 2.0]
    assert stream.verify(s.floats(Kind.MEAS, 0, 3, 2), 2, 3) is None
    assert v.last_reason == "malformed"
    assert v.counts() == {"accepted": 2, "repeats": 0, "rejected": {"malformed": 1}}


def test_secret_from_hex() -> None:
    assert secret_from_hex(" " + SECRET.hex() + "\n") == SECRET
    with pytest.raises(ValueError, match="at least 16 bytes"):
        secret_from_hex("abcd")
    with pytest.raises(ValueError, match="hex"):
        secret_from_hex("zz" * 20)
    with pytest.raises(ValueError, match="at least 16 bytes"):
        RunKeyRing(b"short", RUN)


def test_keys() -> None:
    k = RunKeys("r1")
    assert k.eta(3) == "bipform/r1/agent/3/eta"
    assert k.eta(0) == "bipform/r1/agent/0/eta"
    assert k.u(3) == "bipform/r1/agent/3/u"
    assert k.meas(3) == "bipform/r1/plant/3/meas"
    assert k.config(3) == "bipform/r1/config/agent/3"
    assert k.alive_agent(3) == "bipform/r1/alive/agent/3"
    assert k.alive_orchestrator == "bipform/r1/alive/orchestrator"
    assert k.control == "bipform/r1/control"
    assert k.all_u == "bipform/r1/agent/*/u"
    assert k.all_config == "bipform/r1/config/agent/*"
    for key in (k.eta(12), k.u(12), k.meas(12), k.config(12), k.alive_agent(12)):
        assert k.agent_of(key) == 12
    assert k.agent_of(k.control) is None
    assert k.agent_of("bipform/r2/agent/1/eta") is None
    assert k.agent_of("bipform/r1/agent/x/eta") is None


@pytest.mark.parametrize("bad", ["", "a/b", "a*", "$x", "a b", "-lead", "x" * 65, "r#1", "a?"])
def test_run_id_validation(bad) -> None:
    with pytest.raises(ValueError, match="run id"):
        validate_run_id(bad)
    with pytest.raises(ValueError):
        RunKeys(bad)


def test_run_id_ok() -> None:
    assert validate_run_id("paper_example-2024.01") == "paper_example-2024.01"
    with pytest.raises(ValueError, match="agent id"):
        RunKeys("r").eta(-1)


def test_hkdf_sha256_matches_rfc5869_test_cases():
    from bipform.agents.peer.wire import hkdf_sha256

    # RFC 5869, A.1 (basic) and A.3 (zero-length salt and info)
    okm = hkdf_sha256(
        bytes([0x0B] * 22), bytes(range(0xF0, 0xFA)), salt=bytes(range(0x0D)), length=42
    )
    assert okm.hex() == (
        "3cb25f25faacd57a90434f64d0362f2a2d2d0a90cf1a5a4c5db02d56ecc4c5bf34007208d5b887185865"
    )
    okm = hkdf_sha256(bytes([0x0B] * 22), b"", salt=b"", length=42)
    assert okm.hex() == (
        "8da4e775a563c18f715f802a063c5a31b8a11f5c5ee1879ec3454e5f3c738d2d9d201395faa4b61a96c8"
    )
    # labels separate keys
    assert hkdf_sha256(b"s" * 32, b"a") != hkdf_sha256(b"s" * 32, b"b")
