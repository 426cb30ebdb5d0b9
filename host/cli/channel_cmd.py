"""``polo eval channel``: each scene's channel statistics at the array against published indoor measurements."""

from __future__ import annotations

import argparse
import json

from polo.array import load_array
from polo.cli.common import non_negative_int, positive_int
from polo.cli.main import CommandTree, add_array_option


def register(tree: CommandTree) -> None:
    from polo.sdr.emulator.scene import SCENE_NAMES

    parser = tree.eval.add_parser("channel", help="Rician K, delay spread and azimuth spread of a scene at the array")
    parser.add_argument("--scene", default="room", choices=SCENE_NAMES, help="emulated scene")
    parser.add_argument("--seeds", type=positive_int, default=10, help="scene draws (rooms): --seed, --seed + 1, ...")
    parser.add_argument("--seed", type=non_negative_int, default=0, help="the first scene draw")
    parser.add_argument("--points", type=positive_int, default=40, help="far-range tag positions per scene draw")
    parser.add_argument("--wall-order", type=non_negative_int, default=None,
                        help="image order of the walls instead of the scene's (2): how the statistics converge")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    add_array_option(parser)
    parser.set_defaults(handler=run_channel)


def run_channel(args: argparse.Namespace) -> int:
    from polo.sdr.emulator.channel_stats import evaluate_channel

    array = load_array(args.array)
    result = evaluate_channel(args.scene, args.seeds, args.seed, args.points, array.frequency_hz, args.wall_order)
    if args.json:
        print(json.dumps(result))
        return 0
    print(f"scene {result['scene']}: {args.seeds} draws x {args.points} far-range tags at "
          f"{array.frequency_hz / 1e6:.1f} MHz")
    for key, unit in (("k_factor_db", "dB"), ("delay_spread_ns", "ns"), ("azimuth_spread_deg", "deg")):
        line = f"  {key:20s} median {result[f'{key}_median']:7.2f} {unit}"
        published = result.get(f"{key}_published")
        if published is not None:
            low = "-inf" if published["low"] is None else f"{published['low']:.1f}"
            verdict = "inside" if result["inside_published"][key] else "OUTSIDE"
            line += f"   published {low}..{published['high']:.1f} {unit} ({published['source']}): {verdict}"
        print(line)
    return 0
