"""Simulators: a world model plus one byte-exact simulator per driver (entry points `lvmd.sims`,
in pyproject.toml; lvmd.plugins reads the one list)."""

from __future__ import annotations

#: Scenarios `lvmd sim` can serve (built by `sims.scenarios.build`).
SCENARIOS = {
    "mscms1": "MScMS-I (book §3.2): 16 Cricket beacons on a 3 m ceiling, a probe with listeners A, B",
    "geocom": "one GeoCOM instrument on a pty measuring a reflector moving on a slow circle",
    "emscon": "one emScon laser-tracker server on TCP measuring a reflector moving on a slow circle",
    "tilt": "a CiA 410 inclinometer and a Bosch MM7.10 IMU on a probe, on a socketcand CAN bus",
    "rlat": "4 rotary-laser transmitters and a 2-photodiode V-bar probe on a socketcand CAN receiver node",
    "lighthouse-deck": "a Bitcraze Lighthouse deck (pty, 230,400 Bd) seeing two Lighthouse 2 base stations that "
    "send their factory calibration as OOTX",
    "lighthouse-usb": "a Vive Tracker (2018) served over USB/IP, seeing two Lighthouse 2 base stations that send "
    "their factory calibration as OOTX",
    "lighthouse-radio": "lighthouse-usb's tracker paired to a Watchman dongle (28de:2101): radio reports 0x23/0x24, "
    "raw mode 0 until the driver asks for raw mode 1",
    "workshop": "every family around one probe: 16 Cricket beacons, 2 laser trackers (GeoCOM, emScon), "
    "4 rotary lasers, 12 IR cameras (Wii Remote, PixArt), a CiA 410 inclinometer and an MM7.10",
    "design": "the cameras of a site file from `lvmd design --site-out` (needs --site-in FILE)",
    "mscms1-cal": "book §5.5.4's MScMS-I calibration: --nodes beacons at random on the ceiling, off like a drawing's, "
    "the 700 mm artefact's 5 listeners at 7 floor placements (--hold s each; --rough: not level); "
    "--plan-out, --truth-out, then `lvmd calibrate --live`",
    "mscms1-probe-cal": "a calibration session of MScMS-I by the network method: 16 beacons off like a drawing's, the "
    "probe held at 12 stations (--plan-out, --truth-out)",
    "workshop-cal": "seed 003 §4's acquisition in the workshop: every family's poses off like a drawing's but "
    "lt-1's, the probe's tip on a 4-seat plate at 3 locations (12 stations; --plan-out, --truth-out)",
    "cameras-cal": "book §5.6's marker walk: 12 IR cameras (Wii Remote HID, PixArt pty) with their own lenses, "
    "the site's nominal lens and drawing poses; the artefact's 3 markers, then 60 marker positions",
    "workshop-full": "the workshop at the devices' full rates: emScon 1 kHz, GeoCOM 100 Hz, cameras 100 Hz "
    "(benchmarks/pipeline.py)",
}
