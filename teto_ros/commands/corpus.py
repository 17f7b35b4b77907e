"""``teto corpus import BAG... --out DIR``: recorded event + RGB bags as training scenes."""

from __future__ import annotations

import json
import sys


def register(sub) -> None:
    """Add ``teto corpus``."""
    p = sub.add_parser("corpus", help="training corpora: import recorded event + RGB bags")
    csub = p.add_subparsers(dest="corpus_command", metavar="ACTION")
    imp = csub.add_parser(
        "import",
        help="decode bags (an event topic and an image topic of aligned sensors) into scenes",
        description=(
            "Each BAG becomes DIR/NAME (decoded events, RGB frames at their stamps mapped to the "
            "event sensor time, scene_cache.json) and an entry of DIR/manifest.json (created or "
            "extended). Simulated corpora come from `teto simulate --corpus`."
        ),
    )
    imp.add_argument("bags", nargs="+", metavar="BAG",
                     help="a bag, or a dataset sequence with images (dataset:LAYOUT:FOLDER)")
    imp.add_argument("--out", required=True, help="corpus folder")
    imp.add_argument("--split", default="train", help="split of the imported scenes (train)")
    imp.add_argument("--event-topic", default=None)
    imp.add_argument("--image-topic", default=None)
    imp.add_argument(
        "--sensor-map",
        type=float,
        nargs=4,
        default=None,
        metavar=("SX", "SY", "OX", "OY"),
        help="event -> RGB pixels x_rgb = SX x + OX, y_rgb = SY y + OY "
        "(default: both sensors see the same field of view)",
    )
    imp.add_argument("--allow-partial", action="store_true",
                     help="import what a damaged bag holds (default: refuse it, naming the "
                     "damage); each problem is warned about on stderr")
    imp.set_defaults(func=run_import)
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])


def run_import(args) -> int:
    """Import the bags; print a JSON summary."""
    from teto_ros.train.corpus import corpus_summary, import_bags
    from teto_ros.train.data import SensorMap

    smap = None
    if args.sensor_map is not None:
        sx, sy, ox, oy = args.sensor_map
        smap = SensorMap.from_dict({"sx": sx, "sy": sy, "ox": ox, "oy": oy}, "--sensor-map")
    man = import_bags(
        args.bags,
        args.out,
        split=args.split,
        event_topic=args.event_topic,
        image_topic=args.image_topic,
        sensor_map=smap,
        log=lambda line: print(line, file=sys.stderr),
        allow_partial=args.allow_partial,
    )
    print(json.dumps({"out": args.out, **corpus_summary(man)}))
    return 0
