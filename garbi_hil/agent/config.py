"""The agent's configuration: one dataclass, which is also the command line (CleanRL style).

Every field carries its help text in ``metadata["help"]``; ``garbi_hil.agent.cli`` builds
argparse from it, and the whole dataclass is saved into every dive log's metadata.
"""

from __future__ import annotations

from dataclasses import dataclass, field


def _opt(default, help_text: str, **extra):
    return field(default=default, metadata={"help": help_text, **extra})


@dataclass
class AgentConfig:
    link: str = _opt("udp:0.0.0.0:14550",
                     "pymavlink connection string to the vehicle. 'udp:' listens (binds), as "
                     "in pymavlink and MAVProxy, and meets the emulator's default udpout: to "
                     "14550; also udpin:, udpout:, tcp:, tcpin:, or a serial device. "
                     "MAVSDK-style URLs work too: udp://HOST:PORT listens (as udpin:), "
                     "udpout://, tcp://, tcpin://, serial://DEVICE:BAUD. "
                     "'zenoh': MAVLink over the Zenoh session below, on BlueOS "
                     "mavlink-server's keys (mavlink_raw/out and mavlink_raw/in).")
    zenoh_config: str | None = _opt(None, "Zenoh JSON5 configuration file (as zenoh-python's "
                                    "examples' -c), e.g. for TLS or mutual TLS under "
                                    "transport/link/tls (docs/interfaces.md). The flags below "
                                    "override it.", metavar="FILE", flags=("-c", "--config"))
    zenoh_mode: str | None = _opt(None, "Zenoh session mode. Default: the --config file's, "
                                  "else peer.", choices=("peer", "client", "router"),
                                  flags=("-m", "--zenoh-mode"))
    zenoh_connect: list[str] | None = _opt(
        None, "Zenoh endpoint to connect to, repeatable; --zenoh is the same flag. Default "
        "tcp/127.0.0.1:7447 unless --config or --zenoh-listen is given.", metavar="ENDPOINT",
        flags=("-e", "--zenoh-connect", "--zenoh"))
    zenoh_listen: list[str] | None = _opt(None, "Zenoh endpoint to listen on, repeatable.",
                                          metavar="ENDPOINT", flags=("-l", "--zenoh-listen"))
    zenoh_multicast_scouting: bool = _opt(False, "Enable Zenoh multicast scouting (off unless "
                                          "given, or set by --config).")
    zenoh_cfg: list[str] | None = _opt(None, "Extra Zenoh setting KEY:VALUE, VALUE in JSON5, "
                                       "repeatable (applied last).", metavar="KEY:VALUE")
    vehicle_id: str = _opt("garbi", "Vehicle id: Zenoh keys live under garbi/<vehicle-id>/.")
    camera: str = _opt("zenoh", "Where frames come from: zenoh (the JPEG contract on "
                        "garbi/<vehicle-id>/camera/image), blueos:video/<name>/stream (H.264 "
                        "foxglove.CompressedVideo on the same Zenoh session, as BlueOS), "
                        "sdp:FILE or rtp://HOST:PORT (RTP/H.264), rtsp://... (docs/video.md). "
                        "All but zenoh run in real time.", metavar="SOURCE")
    camera_intrinsics: str | None = _opt(
        None, "Intrinsics of a real camera (it answers no camera/info): a JSON file or "
        "fx=F,fy=F[,cx=C,cy=C], optionally with width and height (the calibrated size). "
        "Default: GARBI's camera model. The frame size comes from the stream.",
        metavar="FILE|fx=..,fy=..")
    target_system: int = _opt(1, "MAVLink system id of the vehicle.")
    target_component: int = _opt(1, "MAVLink component id of the vehicle's autopilot.")
    sysid: int = _opt(255, "The agent's own MAVLink system id, as a ground station. ArduSub "
                      "acts only on MANUAL_CONTROL from its SYSID_MYGCS (default 255) and "
                      "drops the rest without a word: set this to the vehicle's SYSID_MYGCS.")
    compid: int = _opt(190, "The agent's own MAVLink component id (190, "
                       "MAV_COMP_ID_MISSIONPLANNER, as QGroundControl).")
    any_vehicle_type: bool = _opt(False, "Accept a vehicle whose HEARTBEAT type is not "
                                  "MAV_TYPE_SUBMARINE (refused by default: GARBI is a "
                                  "submarine, and a quadrotor must never get these commands).")
    policy: str | None = _opt(None, "Policy file (.npz). Default: the shipped "
                              "policies/garbi_target_reaching.npz.", metavar="PATH")
    from_scratch: bool = _opt(False, "Ignore --policy and start from uniform +-0.1 weights "
                              "drawn from --seed (learn mode), as Algorithm 1 does.")
    learn: bool = _opt(False, "Learn online with OLPOMDP at every step.")
    alpha: float | None = _opt(None, "OLPOMDP step size. Default: the value the policy was "
                               "trained with (its metadata), else the paper's 1e-4.")
    beta: float | None = _opt(None, "OLPOMDP trace discount in [0, 1). Default: the policy's "
                              "training beta (shipped policy: 0.97), else the paper's 0.95.")
    reset_trace: bool | None = _opt(None, "Zero the eligibility trace at each episode start "
                                    "(--no-reset-trace: never, as published). Default: as "
                                    "the policy was trained, else never.")
    entropy: float | None = _opt(None, "Weight kappa of the entropy term in each update "
                                 "(beyond the paper). Default: as the policy was trained "
                                 "(shipped policy: 0.3), else 0.", metavar="KAPPA")
    checkpoint: str | None = _opt(None, "Learn mode: write the learner here atomically (temp "
                                  "file + rename) every --checkpoint-every s and at exit. It "
                                  "is a policy file, usable with --policy.", metavar="PATH")
    checkpoint_every: float = _opt(30.0, "Seconds between checkpoints.", metavar="S")
    resume: bool = _opt(False, "Continue learning from --checkpoint (weights, trace, "
                        "counters and random state).")
    greedy: bool = _opt(False, "Take the most probable action instead of sampling.")
    log: str | None = _opt(None, "MCAP dive log. Default: dives/<UTC time>.mcap.",
                           metavar="PATH.mcap")
    episodes: int | None = _opt(None, "Stop after this many episodes.", metavar="N")
    duration: float | None = _opt(None, "Stop after this many seconds of wall time after the "
                                  "link comes up.", metavar="S")
    signing_key: str | None = _opt(None, "MAVLink 2 signing key file: 32 raw bytes, or a "
                                   "passphrase (key = sha256 of it, as MAVProxy). "
                                   "Unsigned packets are then rejected.", metavar="FILE")
    seed: int = _opt(0, "Seed of the action sampling; episode k asks sim/reset for seed "
                     "<seed> + k.")
    resets: str | None = _opt(None, "JSON file holding a list of sim/reset requests, e.g. "
                              '[{"target": {"x_m": 2.0, "y_m": 0.3}}, {"seed": 7}]: episode k '
                              "sends entry k instead of {\"seed\": <seed> + k} (cycling). "
                              "Without --episodes the dive ends after the last entry. Needs "
                              "the sim/reset queryable.", metavar="FILE")
    progress: bool = _opt(False, "Print one line per finished episode.")
    clock: str = _opt("auto", "realtime: 10 Hz on the wall clock. lockstep: one step per "
                      "sim/step marker. auto: real time until a sim/step marker is seen.",
                      choices=("auto", "realtime", "lockstep"))
    reset: bool = _opt(True, "Reset episodes through the emulator's sim/reset queryable when "
                       "it exists. Without one (--no-reset, a real vehicle) episodes follow "
                       "the real-vehicle protocol: hold neutral, start with the target in "
                       "view, end at success, time-out or target lost (docs/real-vehicle.md).")
    episode_pause: float = _opt(5.0, "Without sim/reset: hold the vehicle neutral at least "
                                "this long after an episode, for the pilot to re-position it.",
                                metavar="S")
    start_frames: int = _opt(5, "Without sim/reset: an episode starts once the target has been "
                             "in view, away from the goal, in this many frames in a row.",
                             metavar="N")
    lost_timeout: float = _opt(5.0, "Without sim/reset: an episode ends when the target has "
                               "been out of view this long.", metavar="S")
    go_button: int | None = _opt(None, "Without sim/reset: also wait before each episode for "
                                 "the pilot to press this joystick button (0-15) on the "
                                 "ground station (its MANUAL_CONTROL buttons).", metavar="N")
    connect_timeout: float = _opt(20.0, "Seconds to wait for the first vehicle heartbeat and "
                                  "camera frame before giving up (exit code 3).", metavar="S")
    link_timeout: float = _opt(3.0, "The vehicle counts as lost after this long without any "
                               "MAVLink message from it (or at once when its liveliness "
                               "token goes).", metavar="S")
    telemetry_hz: float = _opt(10.0, "Rate requested for ATTITUDE, LOCAL_POSITION_NED, "
                               "SERVO_OUTPUT_RAW, SYS_STATUS and SYSTEM_TIME.", metavar="HZ")
    foxglove: str | None = _opt(None, "Serve a live Foxglove WebSocket view of the dive on "
                                "HOST:PORT (Foxglove's default is 127.0.0.1:8765): the dive "
                                "log's channels and schemas, as they are written.",
                                metavar="HOST:PORT")
    flush_interval: float = _opt(0.5, "Close the open MCAP chunk at least this often: the "
                                 "most a crash can lose.", metavar="S")
    weights_every: int = _opt(50, "Learn mode: log a weight snapshot every this many steps "
                              "(and at each episode end).", metavar="STEPS")
    flight_mode: str = _opt("MANUAL", "The ArduSub mode the agent flies in (HEARTBEAT "
                            "custom_mode). It never sets a mode: while the vehicle reports "
                            "another one (a pilot chose it) the agent pauses, the episode is "
                            "aborted, and it goes on when the vehicle is back in this mode.",
                            choices=("MANUAL", "STABILIZE", "ACRO", "ALT_HOLD", "POSHOLD",
                                     "SURFTRAK"))
    rearm_after_failsafe: bool = _opt(False, "Re-arm when a vehicle failsafe (HEARTBEAT "
                                      "status CRITICAL, a failsafe STATUSTEXT, or the agent's "
                                      "own silence past FS_GCS_TIMEOUT or FS_PILOT_TIMEOUT) "
                                      "disarms it mid-dive. Off by default: any disarm the "
                                      "agent did not ask for ends the dive, and a pilot's "
                                      "disarm always does.")
