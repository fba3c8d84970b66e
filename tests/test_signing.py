"""MAVLink 2 signing: the key file, the signature check against pymavlink's own signer and
verifier (an implementation this project did not write), and the simulated autopilot that
requires signing.

Timestamps are hand-placed: T0 is 2026-12-24 00:00 UTC in signing ticks (10 us since 2015).
"""

from __future__ import annotations

import hashlib
import io
import os
import stat
import time
from pathlib import Path
from typing import Any

import pytest
from mavlink_helpers import Gcs, encode, free_udp_port, sim_autopilot

from sim_autopilot.cli import main as sim_main
from sim_autopilot.mav import mavlink
from sim_autopilot.mavlink_vehicle import MavlinkVehicle
from sim_autopilot.modes import FlightMode
from sim_autopilot.vehicle import SimVehicle, VehicleConfig
from swarm_companion import signing
from swarm_companion.bench import FOLLOWER_ID, BenchGeometry, FakeAutopilot
from swarm_companion.cli import main as companion_main
from swarm_companion.gcs.cli import main as gcs_main
from swarm_companion.link import AutopilotLink
from swarm_companion.link_types import CommandResult, LinkConfig, LinkError
from swarm_companion.mavfast import encode_set_attitude_target
from swarm_companion.signing import SignatureCheck, SigningKeyError, Verdict

KEY = bytes(range(32))
OTHER_KEY = bytes(range(1, 33))
UNIX_T0 = 1_797_984_000.0  # 2026-12-24 00:00:00 UTC
T0 = int((UNIX_T0 - 1_420_070_400) * 100_000)  # the same instant in signing ticks
SYSID = 7
MISSIONS = Path(__file__).resolve().parent.parent / "mission_files" / "missions"


def _signer(key: bytes, timestamp: int, src: tuple[int, int] = (255, 190), link_id: int = 1):
    """A pymavlink sender signing with its own code (sign_packet), at ``timestamp``."""
    mav = mavlink.MAVLink(None, *src)
    mav.signing.secret_key = key
    mav.signing.sign_outgoing = True
    mav.signing.link_id = link_id
    mav.signing.timestamp = timestamp
    return mav


def _pymavlink_verifier(key: bytes, timestamp: int) -> Any:
    mav = mavlink.MAVLink(None, 0, 0)
    mav.signing.secret_key = key
    mav.signing.timestamp = timestamp
    return mav


def _heartbeat() -> Any:
    return mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3)


# --- the key file ----------------------------------------------------------------------------


def test_write_key_makes_an_owner_only_file_of_64_hex_digits(tmp_path: Path) -> None:
    path = tmp_path / "uav1.key"
    key = signing.write_key(path)
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    text = path.read_text()
    assert text == key.hex() + "\n" and len(key) == 32
    assert signing.read_key(path) == key
    with pytest.raises(SigningKeyError, match="exists; give --force"):
        signing.write_key(path)
    assert signing.read_key(path) == key  # kept
    assert signing.write_key(path, force=True) != key
    assert [p.name for p in tmp_path.iterdir()] == ["uav1.key"]  # no temporary left


@pytest.mark.parametrize(
    ("content", "mode", "message"),
    [
        (None, 0o600, "No such file"),
        ("00" * 32, 0o644, "mode 0644 lets others read it; run chmod 600"),
        ("00" * 31, 0o600, "expected 64 hex digits .* found 62 characters"),
        ("0g" + "00" * 31, 0o600, "'g' is not a hex digit"),
    ],
)
def test_read_key_names_the_file_and_what_is_wrong(
    tmp_path: Path, content: str | None, mode: int, message: str
) -> None:
    path = tmp_path / "k.key"
    if content is not None:
        path.write_text(content)
        os.chmod(path, mode)
    with pytest.raises(SigningKeyError, match=f"signing key {path}: .*{message}"):
        signing.read_key(path)


# --- the check, against pymavlink's signer -----------------------------------------------------


def test_check_accepts_pymavlink_signatures_and_refuses_replays_forgeries_and_stale() -> None:
    check = SignatureCheck(KEY, clock=lambda: UNIX_T0)
    sender = _signer(KEY, T0)
    first = bytes(_heartbeat().pack(sender))
    assert first[2] & 0x01 and len(first) == 10 + 9 + 2 + 13  # a 9-byte heartbeat, signed
    assert int.from_bytes(first[-12:-6], "little") == T0  # pymavlink stamped it, then +1
    second = bytes(_heartbeat().pack(sender))
    assert check.verify(first) is Verdict.GOOD
    assert check.verify(first) is Verdict.REPLAYED  # the same timestamp again
    assert check.verify(second) is Verdict.GOOD
    assert check.verify(first) is Verdict.REPLAYED  # older than the stream's last
    tampered = bytearray(_heartbeat().pack(sender))
    tampered[12] ^= 0x01  # one payload bit
    assert check.verify(bytes(tampered)) is Verdict.BAD_SIGNATURE
    assert check.verify(bytes(_heartbeat().pack(_signer(OTHER_KEY, T0 + 10)))) is (
        Verdict.BAD_SIGNATURE
    )
    assert check.verify(encode(_heartbeat())) is Verdict.UNSIGNED
    # a new stream (another link id) may be at most 60 s behind the receiver's time: the
    # newest timestamp it accepted (T0 + 1, the second frame) when that is ahead of its clock
    late = _signer(KEY, T0 + 1 - 60 * 100_000 - 1, link_id=2)
    assert check.verify(bytes(_heartbeat().pack(late))) is Verdict.STALE
    in_time = _signer(KEY, T0 + 1 - 60 * 100_000, link_id=3)
    assert check.verify(bytes(_heartbeat().pack(in_time))) is Verdict.GOOD
    c = check.counters
    assert (c.good, c.replayed, c.bad_signature, c.stale) == (3, 2, 2, 1)
    assert c.refused == 5  # unsigned frames are counted by the caller that refuses them


def test_a_forged_frame_far_ahead_does_not_lock_out_the_genuine_stream() -> None:
    """pymavlink's own check records a frame's timestamp before it compares the signature:
    one forgery stamped a year ahead makes it refuse the genuine sender. Ours does not."""
    genuine = _signer(KEY, T0)
    forger = _signer(OTHER_KEY, T0 + 365 * 86_400 * 100_000)  # same stream ids, wrong key
    forged = bytes(_heartbeat().pack(forger))
    real = bytes(_heartbeat().pack(genuine))
    ours = SignatureCheck(KEY, clock=lambda: UNIX_T0)
    assert ours.verify(forged) is Verdict.BAD_SIGNATURE
    assert ours.verify(real) is Verdict.GOOD
    theirs = _pymavlink_verifier(KEY, T0)
    assert theirs.check_signature(bytearray(forged), 255, 190) is False
    assert theirs.check_signature(bytearray(real), 255, 190) is False  # locked out


def test_pymavlink_verifies_the_fast_setpoint_encoder_byte_for_byte() -> None:
    """The companion's own SET_ATTITUDE_TARGET encoder signs exactly as pymavlink does."""
    args = (123_456, SYSID, 1, 0b0000_0111, (0.96, 0.1, 0.2, 0.1), (0.0, 0.0, 0.0), 0.55)
    ours = _signer(KEY, T0, src=(SYSID, 191))
    theirs = _signer(KEY, T0, src=(SYSID, 191))
    ours.seq = theirs.seq = 42
    frame = encode_set_attitude_target(ours, *args)
    msg = mavlink.MAVLink_set_attitude_target_message(*args[:4], list(args[4]), *args[5], args[6])
    assert frame == bytes(msg.pack(theirs))
    assert ours.signing.timestamp == T0 + 1 == theirs.signing.timestamp
    verifier = _pymavlink_verifier(KEY, T0)
    (decoded,) = verifier.parse_buffer(frame)
    assert decoded.get_type() == "SET_ATTITUDE_TARGET" and decoded._signed
    assert verifier.signing.goodsig_count == 1


def test_install_refuses_through_pymavlinks_parser_and_counts_each_kind() -> None:
    parser = mavlink.MAVLink(None, 0, 0)
    parser.robust_parsing = True
    accept_heartbeats = {mavlink.MAVLINK_MSG_ID_HEARTBEAT}
    check = signing.install(
        parser,
        KEY,
        accept_unsigned=lambda msg_id: msg_id in accept_heartbeats,
        sign_outgoing=False,
        clock=lambda: UNIX_T0,
    )
    good = bytes(_heartbeat().pack(_signer(KEY, T0)))
    wrong = bytes(_heartbeat().pack(_signer(OTHER_KEY, T0 + 5)))  # a heartbeat: no free pass
    unsigned_hb = encode(_heartbeat())
    unsigned_cmd = encode(
        mavlink.MAVLink_command_long_message(SYSID, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
    )
    kinds = [
        m.get_type() for m in parser.parse_buffer(good + wrong + unsigned_hb + unsigned_cmd + good)
    ]
    assert kinds == ["HEARTBEAT", "BAD_DATA", "HEARTBEAT", "BAD_DATA", "BAD_DATA"]
    c = check.counters
    assert (c.good, c.bad_signature, c.unsigned_accepted, c.unsigned_refused, c.replayed) == (
        1,
        1,
        1,
        1,
        1,
    )


# --- the autopilot that requires signing --------------------------------------------------------


def _vehicle(require: bool = True, key: bytes | None = KEY) -> MavlinkVehicle:
    return MavlinkVehicle(
        SimVehicle(VehicleConfig()),
        SYSID,
        signing_key=key,
        require_signing=require,
        wall_clock=lambda: UNIX_T0,
    )


def _set_mode(mode: int) -> Any:
    return mavlink.MAVLink_command_long_message(
        SYSID, 1, mavlink.MAV_CMD_DO_SET_MODE, 0, 1, mode, 0, 0, 0, 0, 0
    )


def _types(msgs: list[Any]) -> list[str]:
    return [m.get_type() for m in msgs]


def test_require_signing_refuses_unsigned_changes_and_answers_unsigned_reads() -> None:
    core = _vehicle()
    v = core.vehicle
    setpoints: list[float] = []
    core.on_setpoint = setpoints.append
    mode0 = v.mode
    assert mode0 is not FlightMode.LOITER
    unsigned_changes = [
        _set_mode(FlightMode.LOITER),
        mavlink.MAVLink_set_mode_message(SYSID, 1, FlightMode.LOITER),
        mavlink.MAVLink_param_set_message(SYSID, 1, b"NAV_ROLL_DEG", 20.0, 9),
        mavlink.MAVLink_mission_count_message(SYSID, 1, 3, 0),
        mavlink.MAVLink_set_attitude_target_message(0, SYSID, 1, 7, [1, 0, 0, 0], 0, 0, 0, 0.5),
        mavlink.MAVLink_request_data_stream_message(SYSID, 1, 0, 10, 1),
    ]
    for msg in unsigned_changes:
        assert core.receive(encode(msg)) == []
    assert v.mode is mode0 and v.params["NAV_ROLL_DEG"] == 30.0 and setpoints == []
    read = core.receive(
        encode(mavlink.MAVLink_param_request_read_message(SYSID, 1, b"NAV_ROLL_DEG", -1))
    )
    assert _types(read) == ["PARAM_VALUE"] and read[0].param_value == 30.0
    version = core.receive(
        encode(
            mavlink.MAVLink_command_long_message(
                SYSID, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 0, 148, 0, 0, 0, 0, 0, 0
            )
        )
    )
    assert _types(version) == ["COMMAND_ACK", "AUTOPILOT_VERSION"]
    # signed by pymavlink with the vehicle's key: accepted
    gcs = _signer(KEY, T0)
    ack = core.receive(bytes(_set_mode(FlightMode.LOITER).pack(gcs)))
    assert _types(ack) == ["COMMAND_ACK"] and ack[0].result == mavlink.MAV_RESULT_ACCEPTED
    assert v.mode is FlightMode.LOITER
    replay = bytes(_set_mode(FlightMode.RTL).pack(gcs))
    assert _types(core.receive(replay)) == ["COMMAND_ACK"] and v.mode is FlightMode.RTL
    assert core.receive(replay) == []  # the same frame again
    wrong = bytes(_set_mode(FlightMode.LOITER).pack(_signer(OTHER_KEY, T0 + 100)))
    assert core.receive(wrong) == [] and v.mode is FlightMode.RTL
    c = core.signing.counters if core.signing else None
    assert c is not None
    assert (c.unsigned_refused, c.unsigned_accepted, c.replayed, c.bad_signature, c.good) == (
        6,
        2,
        1,
        1,
        2,
    )
    assert core.counters.rx_bad_datagrams == 0  # refusals are not bad frames
    (status,) = [m for m in _step(core, 0.5) if m.get_type() == "SYS_STATUS"][:1]
    assert status.errors_comm == 8


def _step(core: MavlinkVehicle, sim_s: float) -> list[Any]:
    out: list[Any] = []
    for _ in range(round(sim_s / core.vehicle.dt_s)):
        out += core.step()
    return out


def test_refusals_are_reported_in_a_statustext_at_most_every_5_s() -> None:
    core = _vehicle()
    unsigned = encode(_set_mode(FlightMode.LOITER))
    texts: list[tuple[float, str]] = []
    for i in range(1000):  # 10 s of 10 ms steps, a refused frame at 2.00 s and 5.50 s
        if i in (200, 550, 551):
            core.receive(unsigned)
        for m in core.step():
            if m.get_type() == "STATUSTEXT" and m.text.startswith("signing"):
                texts.append((round(core.vehicle.time_s, 2), m.text))
    assert texts == [
        (5.0, "signing: refused 1 unsigned, 0 bad, 0 replayed"),
        (10.0, "signing: refused 3 unsigned, 0 bad, 0 replayed"),
    ]


def test_a_signing_vehicle_signs_every_frame_it_sends_as_pymavlink_verifies() -> None:
    core = _vehicle(require=False)
    frames = [core.pack(m) for m in _step(core, 1.0)]
    assert len(frames) > 150 and all(f[2] & 0x01 for f in frames)
    verifier = _pymavlink_verifier(KEY, T0)
    msgs = verifier.parse_buffer(b"".join(frames))
    assert len(msgs) == len(frames) and verifier.signing.goodsig_count == len(frames)
    # without --require-signing an unsigned command is obeyed, a wrongly signed one is not
    assert _types(core.receive(encode(_set_mode(FlightMode.LOITER)))) == ["COMMAND_ACK"]
    assert core.vehicle.mode is FlightMode.LOITER
    wrong = bytes(_set_mode(FlightMode.RTL).pack(_signer(OTHER_KEY, T0)))
    assert core.receive(wrong) == [] and core.vehicle.mode is FlightMode.LOITER


def test_require_signing_without_a_key_is_refused() -> None:
    with pytest.raises(ValueError, match="require_signing needs a signing key"):
        _vehicle(key=None)


# --- the command lines ------------------------------------------------------------------------


def test_keygen_writes_a_key_and_says_how_to_install_it(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    path = tmp_path / "uav3.key"
    assert gcs_main(["keygen", str(path)]) == 0
    out = capsys.readouterr().out
    assert f"sim-autopilot ... --signing-key {path} --require-signing" in out
    assert len(signing.read_key(path)) == 32
    assert gcs_main(["keygen", str(path)]) == 2
    assert "the file exists; give --force to replace it" in capsys.readouterr().err
    # MAVProxy's 'signing setup PASSPHRASE' key: SHA-256 of the passphrase, worked out here
    monkeypatch.setattr("sys.stdin", io.StringIO("correct horse\n"))
    assert gcs_main(["keygen", str(path), "--force", "--from-passphrase"]) == 0
    assert signing.read_key(path) == hashlib.sha256(b"correct horse").digest()
    monkeypatch.setattr("sys.stdin", io.StringIO(""))
    assert gcs_main(["keygen", str(tmp_path / "b.key"), "--from-passphrase"]) == 2
    assert "no passphrase on standard input" in capsys.readouterr().err
    assert not (tmp_path / "b.key").exists()


@pytest.mark.parametrize(
    "argv",
    [
        ["--require-signing"],
        ["--signing-key", "{missing}"],
        ["--signing-key", "{open}"],
    ],
)
def test_sim_autopilot_refuses_bad_signing_arguments_with_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], argv: list[str]
) -> None:
    open_key = tmp_path / "open.key"
    open_key.write_text("00" * 32)
    os.chmod(open_key, 0o644)
    argv = [a.format(missing=tmp_path / "none.key", open=open_key) for a in argv]
    with pytest.raises(SystemExit) as e:
        sim_main(argv)
    assert e.value.code == 2
    err = capsys.readouterr().err
    expected = {
        "--require-signing": "--require-signing needs --signing-key FILE",
        str(tmp_path / "none.key"): f"--signing-key: signing key {tmp_path / 'none.key'}: No such",
        str(open_key): "mode 0644 lets others read it",
    }[argv[-1]]
    assert expected in err


def test_companion_refuses_a_bad_key_with_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = tmp_path / "bad.key"
    bad.write_text("xyz")
    os.chmod(bad, 0o600)
    argv = ["--uav-id", "2", "--swarm", "s", "--mavlink", "udpout:127.0.0.1:9", "--signing-key"]
    with pytest.raises(SystemExit) as e:
        companion_main([*argv, str(bad)])
    assert e.value.code == 2
    assert f"--signing-key: signing key {bad}: expected 64 hex digits" in capsys.readouterr().err


# --- over UDP: a real sim-autopilot process and pymavlink's own signing -------------------------


@pytest.mark.process
def test_a_pymavlink_station_signing_by_itself_commands_what_an_unsigned_one_cannot(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    key_file = tmp_path / "uav7.key"
    key = signing.write_key(key_file)
    port = free_udp_port()
    args = ["--sysid", str(SYSID), "--signing-key", str(key_file), "--require-signing"]
    with sim_autopilot(port, args, tmp_path / "sim.log") as proc:
        with (
            Gcs(port, target=SYSID, proc=proc) as signed,
            Gcs(port, sysid=254, target=SYSID, proc=proc) as stranger,
        ):
            signed.conn.setup_signing(key, sign_outgoing=True)  # pymavlink's own signer
            hb = signed.connect()
            assert hb._signed  # pymavlink verified the vehicle's signature
            stranger.connect()  # an unsigned station hears the vehicle (heartbeats are reads)
            ack = signed.command(mavlink.MAV_CMD_DO_SET_MODE, 1, FlightMode.LOITER)
            assert ack.result == mavlink.MAV_RESULT_ACCEPTED
            signed.wait("HEARTBEAT", pred=lambda m: m.custom_mode == FlightMode.LOITER)
            # the stranger's mode change, then a signed read: answered after it was handled
            stranger.mav.command_long_send(
                SYSID, 1, mavlink.MAV_CMD_DO_SET_MODE, 0, 1, FlightMode.RTL, 0, 0, 0, 0, 0
            )
            stranger.mav.param_set_send(SYSID, 1, b"NAV_ROLL_DEG", 10.0, 9)
            # an unsigned read is answered, and after the two frames before it were handled
            stranger.mav.param_request_read_send(SYSID, 1, b"NAV_ROLL_DEG", -1)
            value = stranger.wait("PARAM_VALUE", pred=lambda m: m.param_id == "NAV_ROLL_DEG")
            assert value.param_value == 30.0  # the PARAM_SET did nothing
            text = signed.wait(
                "STATUSTEXT", timeout_s=20.0, pred=lambda m: m.text.startswith("signing")
            )
            assert text.text == "signing: refused 2 unsigned, 0 bad, 0 replayed"
            status = signed.wait("SYS_STATUS")
            assert status.errors_comm == 2
            hb = signed.wait("HEARTBEAT")
            assert hb.custom_mode == FlightMode.LOITER
        # the ground station's mission upload, with the key and without it
        plan = str(MISSIONS / "straight_east.plan")
        link = ["--mavlink", f"udpout:127.0.0.1:{port}", "--sysid", str(SYSID)]
        assert gcs_main(["upload", plan, *link, "--signing-key", str(key_file)]) == 0
        assert gcs_main(["upload", plan, *link, "--timeout-s", "3", "--attempts", "1"]) == 1
        err = capsys.readouterr().err
        assert (
            "(attempt 1 of 1) failed: gave up after 3 s (the vehicle signs its frames, so it may"
            " refuse unsigned ones: give --signing-key FILE)"
        ) in err


# --- the companion's link -----------------------------------------------------------------------


def test_the_companion_link_signs_its_setpoints_and_takes_only_signed_frames() -> None:
    geometry = BenchGeometry()
    with (
        FakeAutopilot(FOLLOWER_ID, geometry, signing_key=KEY) as ap,
        AutopilotLink(
            LinkConfig(f"udpout:127.0.0.1:{ap.port}", system_id=FOLLOWER_ID, signing_key=KEY)
        ) as link,
    ):
        assert "signing_key" not in repr(link.config)  # the secret stays out of logs
        assert all(r is CommandResult.ACCEPTED for r in link.stream_results().values())
        assert link.arm(True) is CommandResult.ACCEPTED
        assert link.request_guided() is CommandResult.ACCEPTED
        for _ in range(3):  # the fast encoder's frames, signed
            t0 = time.perf_counter()
            assert link.send_attitude_target(geometry.q_body_to_ned, 0.5)
            assert ap.next_setpoint_after(t0, timeout_s=5.0) is not None
        assert ap.setpoints_rx == 3
        assert ap.signing is not None and ap.signing.counters.refused == 0
        assert link.counters().rx_signing_refused == 0
        assert link.counters().rx_by_type["GLOBAL_POSITION_INT"] > 0  # the fast path, signed


@pytest.mark.parametrize(
    ("autopilot_key", "expected"),
    [
        (None, r"signing refused \d+ frames \(\d+ unsigned, 0 with a bad signature\)"),
        (OTHER_KEY, r"signing refused \d+ frames \(0 unsigned, \d+ with a bad signature\)"),
    ],
)
def test_a_companion_with_a_key_refuses_an_autopilot_without_it(
    autopilot_key: bytes | None, expected: str
) -> None:
    with FakeAutopilot(FOLLOWER_ID, BenchGeometry(), signing_key=autopilot_key) as ap:
        cfg = LinkConfig(
            f"udpout:127.0.0.1:{ap.port}",
            system_id=FOLLOWER_ID,
            signing_key=KEY,
            heartbeat_timeout_s=2.0,
        )
        with pytest.raises(LinkError, match=f"no HEARTBEAT .* within 2 s; {expected}"):
            AutopilotLink(cfg).open()
