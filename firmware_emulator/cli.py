"""``garbi-emulator``: GARBI as a MAVLink 2 vehicle with a Zenoh camera.

Exit codes: 0 after SIGINT/SIGTERM, 2 on a bad argument or an endpoint that cannot be
opened (one line on stderr, no traceback).
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
from dataclasses import replace
from pathlib import Path

from garbi_hil.cli_common import (
    EXIT_USAGE,
    OneLineParser,
    exit_code,
    non_negative_float,
    positive_float,
)
from garbi_hil.errors import GarbiError

PROG = "garbi-emulator"


def _id(low: int, high: int):
    def parse(text: str) -> int:
        try:
            value = int(text, 0)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
        if not low <= value <= high:
            raise argparse.ArgumentTypeError(f"must lie in [{low}, {high}]: {text!r}")
        return value
    return parse


def _cfg(text: str) -> tuple[str, str]:
    key, sep, value = text.partition(":")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"expected KEY:VALUE, got {text!r}")
    return key, value


def _vehicle_id(text: str) -> str:
    from garbi_hil.contract.errors import ContractError
    from garbi_hil.contract.zenoh_keys import check_vehicle_id
    try:
        return check_vehicle_id(text)
    except ContractError:
        raise argparse.ArgumentTypeError(f"not a valid key chunk: {text!r}") from None


def _foxglove(text: str) -> str:
    from garbi_hil.view.live_view import LiveViewError, parse_address
    try:
        parse_address(text)
    except LiveViewError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


def add_video_arguments(p: argparse.ArgumentParser) -> None:
    """The H.264 camera outputs (firmware_emulator.video, docs/video.md)."""
    v = p.add_argument_group("camera as H.264 (as BlueOS; the JPEG contract stays)")
    v.add_argument("--video-zenoh", metavar="NAME",
                   help="publish each frame as foxglove.CompressedVideo (CDR) on Zenoh key "
                        "video/NAME/stream, as BlueOS's mavlink-camera-manager")
    v.add_argument("--video-rtp", nargs="?", const="udp://127.0.0.1:5600", metavar="URL",
                   help="send RTP/H.264 (payload type 96) to udp://HOST:PORT (alone: "
                        "udp://127.0.0.1:5600, QGroundControl's default video source)")
    v.add_argument("--rtsp", metavar="PORT|URL",
                   help="serve the camera over RTSP, as BlueOS's mavlink-camera-manager: "
                        "PORT (on 127.0.0.1, stream video_stream_0) or rtsp://HOST:PORT/NAME "
                        "(port 0: any free one); RTP over TCP (interleaved) or UDP")
    v.add_argument("--video-sdp", metavar="FILE",
                   help="write the RTP stream's SDP here, for FFmpeg, VLC or GStreamer "
                        "('-': print it after the start line; needs --video-rtp)")


def video_config(args: argparse.Namespace):
    """The VideoConfig the --video-* flags ask for (ValueError on a bad one)."""
    from firmware_emulator.video import VideoConfig
    return VideoConfig(zenoh_name=args.video_zenoh, rtp_url=args.video_rtp,
                       sdp_path=args.video_sdp, rtsp=args.rtsp)


def build_parser() -> argparse.ArgumentParser:
    p = OneLineParser(
        prog=PROG,
        description="Emulate the GARBI AUV: MAVLink 2 vehicle (ArduSub-like) with its "
                    "camera on Zenoh, in real time, faster, or in lockstep with the agent.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    m = p.add_argument_group("MAVLink")
    m.add_argument("--mavlink", action="append", metavar="URL",
                   help="pymavlink connection string, repeatable: udpout:HOST:PORT (send, "
                        "as ArduSub SITL to its GCS), udpin:HOST:PORT (serve, reply to "
                        "senders), tcpin:HOST:PORT (TCP server), tcp:HOST:PORT, udp:, "
                        "udpbcast:. Default udpout:127.0.0.1:14550")
    m.add_argument("--blueos", action="store_true",
                   help="stand in for a BlueOS vehicle: MAVLink also on the Zenoh session, "
                        "on BlueOS mavlink-server's keys (frames on mavlink_raw/out, to the "
                        "vehicle on mavlink_raw/in; JSON on mavlink/out and "
                        "mavlink/{sysid}/{compid}/{NAME}, to the vehicle on mavlink/in), "
                        "and the camera as H.264 on video/<vehicle-id>/stream unless "
                        "--video-zenoh names another stream")
    m.add_argument("--sysid", type=_id(1, 255), default=1, help="vehicle system id")
    m.add_argument("--compid", type=_id(1, 255), default=1, help="vehicle component id")
    m.add_argument("--gcs-sysid", type=_id(1, 255), default=255,
                   help="ground-station system id (SYSID_MYGCS): only its HEARTBEATs feed "
                        "the GCS failsafe and only its MANUAL_CONTROL and RC overrides drive "
                        "the vehicle")
    m.add_argument("--signing-key", metavar="FILE",
                   help="enable MAVLink 2 signing; FILE holds the 32-byte key, or a "
                        "passphrase whose SHA-256 is the key (as MAVProxy)")
    z = p.add_argument_group("Zenoh")
    z.add_argument("-c", "--config", "--zenoh-config", metavar="FILE",
                   help="Zenoh JSON5 configuration file (e.g. TLS or mutual-TLS endpoints, "
                        "access control); the flags below override it where given")
    z.add_argument("-m", "--zenoh-mode", choices=("peer", "client", "router"), default=None,
                   help="Zenoh session mode (default peer, or the config file's)")
    z.add_argument("-l", "--zenoh-listen", "--listen", action="append", metavar="ENDPOINT",
                   help="endpoint to listen on, repeatable (default tcp/127.0.0.1:7447 "
                        "unless --zenoh-connect or --config is given)")
    z.add_argument("-e", "--zenoh-connect", "--connect", action="append", metavar="ENDPOINT",
                   help="router or peer endpoint to connect to, repeatable")
    z.add_argument("--zenoh-multicast-scouting", action="store_true", default=None,
                   help="enable multicast scouting (off by default, or the config file's)")
    z.add_argument("--zenoh-cfg", "--cfg", action="append", type=_cfg, default=[],
                   metavar="KEY:VALUE", help="extra Zenoh setting, VALUE in JSON5")
    z.add_argument("--vehicle-id", type=_vehicle_id, default="garbi",
                   help="keys are published under garbi/<vehicle-id>/")
    s = p.add_argument_group("simulation")
    s.add_argument("--seed", type=_id(0, 2**32 - 1), default=0,
                   help="seed of the reset distribution, frame noise and drops")
    clock = s.add_mutually_exclusive_group()
    clock.add_argument("--lockstep", action="store_true",
                       help="each MANUAL_CONTROL advances one control period")
    clock.add_argument("--speed", type=positive_float, default=1.0, metavar="X",
                       help="free-running at X times real time")
    s.add_argument("--mismatch", metavar="FILE|PRESET",
                   help="model mismatch: a preset (heavy, light, weak-thrusters, draggy, "
                        "dead-band, camera-noise, frame-drops, latency-100ms, "
                        "command-latency-100ms), several joined by commas, or a JSON file")
    s.add_argument("--params", metavar="FILE",
                   help="JSON of garbi_hil.core.params.GarbiParams fields (default: nominal)")
    r = p.add_argument_group("camera rendering")
    r.add_argument("--noise", type=non_negative_float, default=None, metavar="STD",
                   help="sensor noise std in grey levels (default 3)")
    r.add_argument("--blur", type=non_negative_float, default=0.0, metavar="SIGMA",
                   help="Gaussian blur sigma [px]")
    r.add_argument("--turbidity", type=non_negative_float, default=0.0, metavar="C",
                   help="target contrast decays as exp(-C * distance)")
    r.add_argument("--light", type=non_negative_float, default=1.0, metavar="GAIN",
                   help="illumination gain")
    r.add_argument("--jpeg-quality", type=_id(1, 100), default=90, metavar="Q")
    add_video_arguments(p)
    p.add_argument("--foxglove", nargs="?", const="127.0.0.1:8765", type=_foxglove,
                   metavar="HOST:PORT",
                   help="serve the ground truth live to Foxglove over WebSocket (alone: "
                        "127.0.0.1:8765; port 0: any free one): the true pose, the target, "
                        "sim/state, the camera frames with their calibration and the "
                        "transforms ned -> base_link -> camera, under /truth/")
    p.add_argument("--stats-json", metavar="FILE",
                   help="write loop statistics on exit: tick lateness, frames, link counters, "
                        "internal errors, reply failures, physics faults, refused resets")
    return p


def _fail(message: str, code: int = EXIT_USAGE) -> int:
    sys.stderr.write(f"{PROG}: error: {message}\n")
    return code


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    # heavy imports after parsing, so --help and bad arguments answer fast
    from firmware_emulator import mismatch as mismatch_mod
    from firmware_emulator.emulator import Emulator, EmulatorConfig
    from firmware_emulator.renderer import RenderOptions
    from firmware_emulator.zenoh_io import ZenohOptions
    from garbi_hil.core.params import GarbiParams
    from garbi_hil.link import pymavlink_adapter
    from garbi_hil.link.signing import load_signing_key

    warning = pymavlink_adapter.check_version()
    if warning:
        sys.stderr.write(f"{PROG}: warning: {warning}\n")

    try:
        mismatch = mismatch_mod.load(args.mismatch)
        key = load_signing_key(args.signing_key) if args.signing_key else None
        params = GarbiParams()
        if args.params:
            try:
                params = GarbiParams.from_dict(json.loads(Path(args.params).read_text()))
            except OSError as exc:
                raise ValueError(f"cannot read {args.params}: {exc.strerror}") from None
            except (json.JSONDecodeError, TypeError) as exc:
                raise ValueError(f"bad params file {args.params}: {exc}") from None
        render = replace(RenderOptions(), blur_sigma_px=args.blur,
                         turbidity_per_m=args.turbidity, light_gain=args.light,
                         jpeg_quality=args.jpeg_quality)
        if args.noise is not None:
            render = replace(render, noise_std=args.noise)
        video = video_config(args)
        if args.blueos and video.zenoh_name is None:
            video = video.with_zenoh(args.vehicle_id)  # BlueOS's camera-manager key
    except GarbiError as exc:  # a signing key file refused
        return _fail(str(exc), exit_code(exc))
    except ValueError as exc:
        return _fail(str(exc))

    listen = args.zenoh_listen or (
        [] if args.zenoh_connect or args.config else ["tcp/127.0.0.1:7447"])
    if args.config and not Path(args.config).is_file():
        return _fail(f"cannot read Zenoh config file {args.config}")
    config = EmulatorConfig(
        mavlink=args.mavlink or ["udpout:127.0.0.1:14550"], sysid=args.sysid,
        compid=args.compid, gcs_sysid=args.gcs_sysid, signing_key=key,
        vehicle_id=args.vehicle_id,
        zenoh=ZenohOptions(mode=args.zenoh_mode, listen=listen,
                           connect=args.zenoh_connect or [],
                           multicast_scouting=args.zenoh_multicast_scouting,
                           cfg=args.zenoh_cfg, config_file=args.config),
        seed=args.seed, lockstep=args.lockstep, speed=args.speed, mismatch=mismatch,
        render=render, params=params, video=video, blueos=args.blueos)

    stop_requested = []

    def on_signal(signum, _frame):
        stop_requested.append(signum)
        if emulator is not None:
            emulator.request_stop()

    emulator = None
    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        try:
            emulator = Emulator(config)
        except GarbiError as exc:  # a MAVLink or Zenoh endpoint that cannot be opened
            return _fail(str(exc), exit_code(exc))
        except ValueError as exc:  # a model that cannot be integrated stably
            return _fail(str(exc))
        if args.foxglove is not None:
            from firmware_emulator import live_view
            try:
                emulator.live = live_view.start(args.foxglove, emulator.sim.nominal.camera,
                                                emulator.sim.nominal.task)
            except GarbiError as exc:  # the live view's address cannot be served
                emulator.close()
                return _fail(str(exc), exit_code(exc))
        if stop_requested:
            _close(emulator)
            return 0
        print(_startup_line(emulator, config, mismatch, args), flush=True)
        if emulator.video is not None and config.video.sdp_path == "-":
            print(emulator.video.sdp, end="", flush=True)
        try:
            emulator.run()
        finally:
            if args.stats_json:
                stats = emulator.stats()
                if emulator.live is not None:
                    stats["foxglove"] = emulator.live.stats()
                try:
                    Path(args.stats_json).write_text(json.dumps(stats, indent=1))
                except OSError as exc:
                    sys.stderr.write(f"{PROG}: cannot write {args.stats_json}: "
                                     f"{exc.strerror}\n")
            _close(emulator)
        return 0
    except KeyboardInterrupt:  # a second Ctrl-C during shutdown
        return 0
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def _close(emulator) -> None:
    if emulator.live is not None:
        emulator.live.close()
    emulator.close()


def _startup_line(emulator, config, mismatch, args) -> str:
    from garbi_hil.contract import zenoh_keys as zk

    keys = emulator.keys
    published = [zk.IMAGE, zk.INFO, zk.THRUSTERS, zk.STATE] + (
        [zk.STEP] if config.lockstep else [])
    links = []
    for link in emulator.mavlink.links:
        addr = link.bound_address
        text = link.url
        if addr and link.url.startswith(("udpin:", "udp:", "tcpin:")):
            text = f"{link.url.split(':', 1)[0]}:{addr[0]}:{addr[1]}"
        links.append(text)
    mode = "lockstep" if config.lockstep else (
        "real time" if config.speed == 1.0 else f"{config.speed:g}x real time")
    extras = []
    if config.signing_key is not None:
        extras.append("signed")
    if not mismatch.is_nominal:
        extras.append(f"mismatch {args.mismatch}")
    if emulator.live is not None:
        extras.append(f"ground truth on Foxglove {emulator.live.url}")
    if emulator.video is not None:
        extras.append(f"camera also as {emulator.video.describe()}")
    return (f"{PROG}: vehicle {config.sysid}/{config.compid} (GCS sysid {config.gcs_sysid}) "
            f"on MAVLink {', '.join(links)}; Zenoh {config.zenoh.describe()}, publishing "
            f"{keys.prefix}/{{{','.join(published)}}}, queryable {keys.reset}; "
            f"{mode}, seed {config.seed}"
            + (f", {', '.join(extras)}" if extras else ""))


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
