"""Stills of a Meshcat replay at chosen times, and their screenshots in headless Chromium.

A replay written by ``Meshcat.StaticHtml`` (the jobs' ``replay_*.html``) plays its animation
from page load, so a screenshot catches an uncertain instant. This tool rewrites the replay as
one static page per requested time: the animation command is replaced by the transforms and
properties its tracks hold at that frame. With Chromium installed (Debian's ``chromium``) it
also writes ``<page>.png``::

    python scripts/replay_stills.py results/cartpole_state/replay_handover.html 0.5 2.0 \
        --output /tmp/stills

Needs ``msgpack`` (it comes with the cluster extra's ``ray``).
"""

import argparse
import base64
import re
import shutil
import subprocess
from pathlib import Path

import msgpack
import numpy as np

_COMMAND = re.compile(r'base64,([A-Za-z0-9+/=]+)"')


def _matrix(position, quaternion) -> list[float]:
    """Column-major 4x4 of three.js's ``position`` and ``quaternion`` (x, y, z, w)."""
    x, y, z, w = quaternion
    rotation = np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )
    matrix = np.eye(4)
    matrix[:3, :3], matrix[:3, 3] = rotation, position
    return matrix.T.reshape(-1).tolist()


def _value_at(track: dict, frame: int):
    """The track's last key at or before ``frame`` (its first before the first key)."""
    keys = track["keys"]
    chosen = keys[0]
    for key in keys:
        if key["time"] <= frame:
            chosen = key
    return chosen["value"]


def _still_commands(animation: dict, frame: int) -> list[dict]:
    commands = []
    for item in animation["animations"]:
        path, tracks = item["path"], {t["name"]: t for t in item["clip"]["tracks"]}
        if ".position" in tracks:
            position = _value_at(tracks[".position"], frame)
            quaternion = _value_at(tracks[".quaternion"], frame)
            matrix = _matrix(position, quaternion)
            commands.append({"type": "set_transform", "path": path, "matrix": matrix})
        for name, track in tracks.items():
            if name not in (".position", ".quaternion"):
                value = _value_at(track, frame)
                commands.append(
                    {"type": "set_property", "path": path, "property": name[1:], "value": value}
                )
    return commands


def _encode(command: dict) -> str:
    return base64.b64encode(msgpack.packb(command)).decode()


def write_still(html: str, time: float, path: Path) -> Path:
    """``html`` (a Meshcat replay) frozen at ``time`` seconds, written to ``path``."""

    def replace(match: re.Match) -> str:
        data = base64.b64decode(match.group(1))
        if b"set_animation" not in data[:40]:
            return match.group(0)
        animation = msgpack.unpackb(data, raw=False, strict_map_key=False)
        frame = int(round(time * animation["animations"][0]["clip"]["fps"]))
        encoded = [_encode(c) for c in _still_commands(animation, frame)]
        # One fetch per command, as Meshcat's own page does.
        joiner = '")\n    .then(res => res.arrayBuffer())\n    .then(buffer => viewer.handle_command_bytearray(new Uint8Array(buffer)));\n\nfetch("data:application/octet-binary;base64,'  # noqa: E501
        return "base64," + joiner.join(encoded) + '"'

    path.write_text(_COMMAND.sub(replace, html), encoding="utf-8")
    return path


def screenshot(page: Path, size: tuple[int, int] = (900, 520)) -> Path | None:
    """``page``'s screenshot as ``<page>.png`` with headless Chromium (``None`` without it)."""
    browser = shutil.which("chromium") or shutil.which("chromium-browser")
    if browser is None:
        return None
    png = page.with_suffix(".png")
    arguments = [browser, "--headless=new", "--no-sandbox", "--enable-unsafe-swiftshader"]
    arguments += ["--use-angle=swiftshader", f"--window-size={size[0]},{size[1]}"]
    arguments += ["--virtual-time-budget=3000", f"--screenshot={png}", page.resolve().as_uri()]
    subprocess.run(arguments, check=True, capture_output=True, timeout=120)
    return png


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("replay", type=Path, help="a Meshcat replay (HTML)")
    parser.add_argument("times", type=float, nargs="+", help="seconds into the replay")
    parser.add_argument("--output", type=Path, help="folder (default: the replay's)")
    args = parser.parse_args()
    output = args.output or args.replay.parent
    output.mkdir(parents=True, exist_ok=True)
    html = args.replay.read_text(encoding="utf-8")
    for time in args.times:
        page = write_still(html, time, output / f"{args.replay.stem}_at_{time:g}s.html")
        png = screenshot(page)
        print(f"wrote {page}" + (f" and {png}" if png else " (no chromium: no screenshot)"))


if __name__ == "__main__":
    main()
