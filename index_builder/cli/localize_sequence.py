"""``vloc localize --sequence DIR``: send a folder of frames, in file order, to a running
server's ``POST /localize/sequence`` as one session (requests of at most
``MAX_SEQUENCE_UPLOAD_FRAMES`` frames), and print each frame's answer beside the track."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from tqdm import tqdm

from index_builder.cli.client import error_message, server_json, unreachable_message
from services.common.datasets import IMAGE_SUFFIXES
from services.contracts.options import MAX_SEQUENCE_UPLOAD_FRAMES


def frame_files(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)


def describe_frame(path: Path, frame: dict) -> str:
    answer, track = frame["answer"], frame["track"]
    loc = answer.get("location")
    single = f"{loc['lat']:.6f},{loc['lon']:.6f} conf {loc['confidence']:.2f}" if loc else "no answer"
    if track:
        flag = "  RELOCALIZED" if track["relocalized"] else ""
        tracked = f"{track['lat']:.6f},{track['lon']:.6f} within {track['accuracy_m']:.0f} m conf {track['confidence']:.2f}{flag}"
    else:
        tracked = frame["track_reason"]
    return f"{frame['index']:5d} {path.name[-40:]:<40} frame {single:<34} track {tracked}"


def cmd_localize_sequence(args, options: dict, connection: dict) -> int:
    """``connection``: the key and CA every request carries (:func:`connection_options`)."""
    import httpx

    folder = Path(args.image)
    if not folder.is_dir():
        print(f"error: --sequence needs a folder of frames; {folder} is not one", file=sys.stderr)
        return 2
    files = frame_files(folder)
    if not files:
        print(f"error: no images ({', '.join(sorted(IMAGE_SUFFIXES))}) in {folder}", file=sys.stderr)
        return 2
    session, frames = "new", []
    url = f"{args.server.rstrip('/')}/localize/sequence"
    # the bar only on a terminal: written to a file beside the frame lines it stays at 0 %
    bar_off = args.json or not sys.stderr.isatty()
    with tqdm(total=len(files), desc="frames", unit="frame", disable=bar_off, file=sys.stderr) as bar:
        for start in range(0, len(files), MAX_SEQUENCE_UPLOAD_FRAMES):
            chunk = files[start : start + MAX_SEQUENCE_UPLOAD_FRAMES]
            try:
                response = httpx.post(
                    url,
                    files=[("images", (p.name, p.read_bytes())) for p in chunk],
                    data={"options": json.dumps(options), "session": session, "first_index": str(start)},
                    timeout=args.timeout * len(chunk),
                    **connection,
                )
            except httpx.HTTPError as exc:
                print(unreachable_message(args.server, exc), file=sys.stderr)
                return 2
            body = server_json(response, args.server)
            if response.status_code != 200:
                print(f"error {response.status_code}: {error_message(body)}", file=sys.stderr)
                return 1
            session = body["session"]
            for path, frame in zip(chunk, body["frames"]):
                frame["answer"].pop("images", None)
                frames.append(frame)
                if not args.json:
                    tqdm.write(describe_frame(path, frame), file=sys.stdout)
            bar.update(len(chunk))
    if args.json:
        print(json.dumps({"session": session, "frames": frames}, indent=1))
    return 0
