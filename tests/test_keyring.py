"""Protocol v2 keys: the key schedule, sealed CONFIG keys, key files, and the test vectors of
specs/protocol.md section 19 (read from the document itself)."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
from bipform.agents.peer.keyring import (
    JoinKeyRing,
    PeerKeyRing,
    ProcessKey,
    RunKeyRing,
    agents_label,
    join_key,
    parse_process_label,
    process_secret,
    seal_key,
)
from bipform.agents.peer.sealing import open_keys, seal_keys
from bipform.agents.peer.wire import FMU_BASE, Kind, Signer, Verifier, channel_of

from bipform.errors import ProtocolError

SPEC = Path(__file__).resolve().parents[1] / "specs" / "protocol.md"
S = bytes(range(32))
RUN = "vectors-1"


def _section19() -> str:
    text = SPEC.read_text(encoding="utf-8")
    return text[text.index("## 19. Test vectors") :]


def _table() -> dict[str, str]:
    rows = re.findall(r"^\| (.+?) \| `([0-9a-f]{64})` \|$", _section19(), re.M)
    return {name: value for name, value in rows}


def _messages() -> list[str]:
    return re.findall(r"^  `([0-9a-f]{100,})`$", _section19(), re.M)


def _ring() -> RunKeyRing:
    return RunKeyRing(S, RUN, out={0: (1,), 3: (1, 5)}, control=(1, 3, 5))


def test_spec_vectors_keys() -> None:
    table = _table()
    assert len(table) == 8
    p = process_secret(S, RUN, "agents/3")
    assert table['P of `agents/3` = HKDF(S, "bipform/v2/vectors-1/process/agents/3")'] == p.hex()
    assert table['J = HKDF(P, "bipform/v2/vectors-1/join")'] == join_key(p, RUN).hex()
    assert table['E = HKDF(P, "bipform/v2/vectors-1/seal")'] == seal_key(p, RUN).hex()
    ring = _ring()
    for ch in ("link/3->1", "link/3->5", "orch/1", "orch/3", "orch/5"):
        assert table[ch] == ring.key(ch).hex(), ch  # type: ignore[union-attr]


def test_spec_vectors_messages_and_box() -> None:
    eta, control, join = (bytes.fromhex(m) for m in _messages()[:3])
    ring = _ring()
    s = Signer(ring, RUN)
    assert s.floats(Kind.ETA, 3, 3, 7, np.array([1.0, -0.5])) == eta
    stop = {"cmd": "stop", "reason": "run complete"}
    assert s.json(Kind.CONTROL, 0, 0, 2, stop) == control
    p = process_secret(S, RUN, "agents/3")
    js = Signer(JoinKeyRing(join_key(p, RUN)), RUN)
    assert js.json(Kind.JOIN, 3, 3, 0, {"agent": 3, "process": "agents/3", "protocol": 2}) == join
    box = re.search(r"box `([0-9a-f]+)`", _section19())
    assert box is not None
    sealed = seal_keys(p, RUN, 3, {"orch/3": ring.key("orch/3")}, out={3: (1, 5)}, nonce=bytes(12))  # type: ignore[dict-item]
    assert sealed == {"nonce": "00" * 12, "box": box.group(1)}
    keys, out = open_keys(p, RUN, 3, sealed, who="agent 3")
    assert keys == {"orch/3": ring.key("orch/3")} and out == {3: (1, 5)}
    # each receiver verifies its own entry, with only the keys it was handed
    for me in (1, 5):
        agent = PeerKeyRing()
        agent.add(ring.agent_keys(me))
        assert Verifier(agent, RUN, me=me).verify(eta, kinds=Kind.ETA, sender=3) is not None
        assert Verifier(agent, RUN, me=me).verify(control, kinds=Kind.CONTROL) is not None


def test_agent_keys_are_its_own_links_only() -> None:
    ring = RunKeyRing(S, RUN, out={0: (1, 4), 4: (1, 2), 1: (2, 3), 2: (5,)}, control=(1, 2))
    assert sorted(ring.agent_keys(1)) == [
        "link/0->1",
        "link/1->2",
        "link/1->3",
        "link/4->1",
        "orch/1",
    ]
    assert sorted(ring.agent_keys(5)) == ["link/2->5", "orch/5"]


def test_insider_cannot_sign_as_another_agent_or_the_orchestrator() -> None:
    """Agent 2 holds every key it was handed; none of them signs for agent 1 as agent 4, as
    the orchestrator, or as agent 5."""
    ring = RunKeyRing(S, RUN, out={0: (1,), 4: (1, 2), 2: (1,)}, control=(1, 2))
    insider = PeerKeyRing()
    insider.add(ring.agent_keys(2), out={2: (1,)})
    victim = PeerKeyRing()
    victim.add(ring.agent_keys(1))
    v = Verifier(victim, RUN, me=1)
    forge = Signer(insider, RUN)
    # every message kind the victim receives, claimed from someone else: no key to sign it
    for kind, sender, subject in ((Kind.ETA, 4, 4), (Kind.MEAS, 0, 1), (Kind.CONTROL, 0, 0)):
        with pytest.raises(ProtocolError, match="no key to sign"):
            forge.encode(kind, sender, subject, 1, b"{}", to=[1])
    # so the insider's best try is to MAC with a key it has (its own channel): rejected
    for kind, sender, subject, n in ((Kind.ETA, 4, 4, 4), (Kind.MEAS, 0, 1, 4)):
        body = Signer(_FixedKey(insider.key("orch/2")), RUN)
        data = body.floats(kind, sender, subject, 1, np.zeros(n), to=[1])
        assert v.verify(data, kinds=kind, sender=sender, subject=subject) is None
    data = Signer(_FixedKey(insider.key("orch/2")), RUN).json(
        Kind.CONTROL, 0, 0, 1, {"cmd": "abort", "reason": "forged"}, to=[1, 2]
    )
    assert v.verify(data, kinds=Kind.CONTROL, sender=0, subject=0) is None
    # and the orchestrator's verifier takes no U of agent 5 MACed by agent 2
    orch = Verifier(ring, RUN, me=0)
    data = Signer(_FixedKey(insider.key("orch/2")), RUN).floats(
        Kind.U, 5, 5, 0, np.zeros(3), to=[0]
    )
    assert orch.verify(data, kinds=Kind.U, sender=5, subject=5) is None
    assert v.rejected == {"bad_mac": 3} and orch.rejected == {"bad_mac": 1}


class _FixedKey:
    """A forger's ring: one key it holds, used for whatever it signs."""

    def __init__(self, key: bytes | None) -> None:
        assert key is not None
        self._key = key

    def key(self, channel: str) -> bytes:
        return self._key

    def receivers(self, kind: int, sender: int, subject: int) -> tuple[int, ...]:
        return (0,)


def test_channels() -> None:
    assert channel_of(Kind.ETA, 3, 3, 1) == "link/3->1"
    assert channel_of(Kind.MEAS, 0, 4, 4) == "orch/4"
    assert channel_of(Kind.U, 4, 4, 0) == "orch/4"
    assert channel_of(Kind.BEAT, 4, 4, 0) == "orch/4"
    assert channel_of(Kind.CONTROL, 0, 0, 2) == "orch/2"
    assert channel_of(Kind.CONTROL, 0, 0, FMU_BASE + 6) == "fmu/6"
    assert channel_of(Kind.PLANT_STEP, 0, 6, FMU_BASE + 6) == "fmu/6"
    assert channel_of(Kind.CONFIG, 0, 3, 3) == "join"


def test_sealed_keys_open_only_for_their_process_and_agent() -> None:
    p3 = process_secret(S, RUN, "agents/3")
    p4 = process_secret(S, RUN, "agents/4")
    sealed = seal_keys(p3, RUN, 3, {"orch/3": b"k" * 32})
    with pytest.raises(ProtocolError, match="do not open"):
        open_keys(p4, RUN, 3, sealed, who="agent 3")
    with pytest.raises(ProtocolError, match="do not open"):
        open_keys(p3, RUN, 4, sealed, who="agent 3")  # moved to another agent's CONFIG
    bad = dict(sealed, box=sealed["box"][:-2] + ("00" if sealed["box"][-2:] != "00" else "01"))
    with pytest.raises(ProtocolError, match="do not open"):
        open_keys(p3, RUN, 3, bad, who="agent 3")


def test_key_file_round_trip_and_refusals() -> None:
    key = ProcessKey(RUN, agents_label([2, 1]), process_secret(S, RUN, "agents/1,2"))
    assert key.process == "agents/1,2" and key.ids == frozenset({1, 2}) and key.role == "agents"
    text = key.to_text()
    assert S.hex() not in text
    assert ProcessKey.from_text(text) == key
    assert json.loads(text)["bipform_key"] == 2
    with pytest.raises(ValueError, match="bare hex run secret .* version 1"):
        ProcessKey.from_text(S.hex(), source="--key-file run.key")
    with pytest.raises(ValueError, match="not a bipform key file"):
        ProcessKey.from_text("{nope", source="k")
    with pytest.raises(ValueError, match="process label"):
        parse_process_label("agents/")


def test_process_secrets_differ_per_label_and_run() -> None:
    a = process_secret(S, RUN, "agents/1")
    assert a != process_secret(S, RUN, "agents/2")
    assert a != process_secret(S, "other", "agents/1")
    assert a != process_secret(S, RUN, "plants/1")
