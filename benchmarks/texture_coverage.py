"""Which wall textures the evaluation maps use, and how many of them a pretraining texture pool holds.

Place features pretrained on generated mazes see only the textures of their pool
(:data:`torchrl_sfl.pretraining.data.TEXTURE_POOLS`); this counts, for each evaluation map, the
distinct texture names on its sidedefs (upper, lower and middle slots that hold a texture) and
the share of those slots whose texture is in each pool. It reads the maps only; nothing is
trained on them.

Usage:
    python benchmarks/texture_coverage.py            # Test-1, Test-2, Test-4, Test-6, the SGM-Map base
"""

from __future__ import annotations

import argparse
import collections
import json
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SPTM = ROOT.parent / "shared" / "maps" / "sptm"
#: label -> (WAD file in the SPTM folder, map)
MAPS = {
    "Test-1": ("deepmind_small.wad_manymaps_test.wad", "MAP05"),
    "Test-2": ("open_space_five.wad_manymaps_test.wad", "MAP05"),
    "Test-4": ("office1.wad_manymaps_test.wad", "MAP05"),
    "Test-6": ("office2.wad_manymaps_test.wad", "MAP05"),
    "SGM-Map base": ("D3_battle_navigation_split.wad", "MAP01"),
}


def texture_coverage(path, map_name: str) -> dict:
    """Distinct wall textures of one map and the share of its texture slots in each pool.

    Returns:
        ``{"textures": {name: slots}, "slots": n, "in_pool": {pool: fraction of slots}}``.
    """
    from torchrl_sfl.envs.mazes import DEFAULT_TEXTURES
    from torchrl_sfl.envs.wad import read_map
    from torchrl_sfl.pretraining.data import TEXTURE_POOLS, pool_textures

    if not Path(path).is_file():
        raise FileNotFoundError(f"{path} not found: the SPTM maps live in ../shared/maps/sptm/")
    counts = collections.Counter(t.upper() for side in read_map(path, map_name).side_textures for t in side
                                 if t and t != "-")
    n = sum(counts.values())
    pools = {}
    for pool in TEXTURE_POOLS:
        walls = pool_textures(pool)[0]
        names = set(DEFAULT_TEXTURES if walls is None else walls)
        pools[pool] = sum(v for t, v in counts.items() if t in names) / n if n else float("nan")
    return {"textures": dict(counts.most_common()), "slots": n, "in_pool": pools}


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--json", default=None, help="write the counts here")
    args = p.parse_args(argv)
    out = {}
    print("| map | distinct wall textures | texture slots | in the default pool | in the freedoom2 pool |")
    print("|---|---|---|---|---|")
    for label, (wad, map_name) in MAPS.items():
        r = out[label] = texture_coverage(SPTM / wad, map_name)
        print(f"| {label} ({wad.split('.')[0]} {map_name}) | {len(r['textures'])} | {r['slots']} | "
              f"{100 * r['in_pool']['default']:.0f} % | {100 * r['in_pool']['freedoom2']:.0f} % |")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))
    return out


if __name__ == "__main__":
    main()
