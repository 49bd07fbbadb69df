"""Ensembles: M drums of one scene advanced by the same launches, each member a fill seed at a
parameter point.

The points are the Cartesian product of the swept values (`[ensemble] sweep`, or `simulate
--sweep KEY=V1,V2,...`); each point gets `members` drums with fill seeds [fill] seed, seed + 1, ...
A member is a whole one-drum Config: the base scene with its overrides, validated as a scene
file is, so a member of an ensemble and the same scene run alone are the same drum
(kernels/dem.py "Members": its own contact laws and drive, the cell grid keyed by member).

What may differ between members is what the kernels hold per member or per sphere (VARIABLE_KEYS);
the drum, gravity, neighbour list, time stepping and output are the base scene's. The DEM step is
the smallest any member needs.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
from dataclasses import dataclass

from warp_tumbler.config import Config, ConfigError, config_from_dict, config_to_dict

# the keys a member may change: per-member contact laws and drive, the per-sphere arrays' length
VARIABLE_KEYS = ("fill.seed", "drum.rotation_rpm", "drum.spin_up_time", "particles.count")
VARIABLE_SECTIONS = ("contact",)
INTEGER_KEYS = ("fill.seed", "particles.count")
# drums in one run: each holds its own copy of the cell grid (~1200 cells of the seed drum, 8 slots
# each), so 65536 seed drums take ~2.5 GB of cells besides 22M spheres' state
MAX_MEMBERS = 65536


def may_vary(key: str) -> bool:
    return key in VARIABLE_KEYS or key.split(".", 1)[0] in VARIABLE_SECTIONS


@dataclass(frozen=True, kw_only=True)
class Member:
    """One drum of an ensemble: `cfg` is the base scene with `overrides` (dotted key -> value)."""

    index: int
    point: int  # index of the parameter point (members of a point differ in fill seed only)
    seed: int
    overrides: dict
    cfg: Config


@dataclass(frozen=True, kw_only=True)
class Ensemble:
    """The members of an ensemble run: all of them, or a contiguous range (`member_range`) that one
    process runs of a larger ensemble (simulate --member-range, --devices; `warp-tumbler gather`
    joins the parts' files)."""

    base: Config
    members: tuple
    sweep: tuple  # ((dotted key, (values, ...)), ...)
    members_per_point: int
    member_range: tuple | None = None  # (first, stop) of the whole ensemble's members, for a part
    full_count: int | None = None  # the whole ensemble's member count, for a part

    @property
    def count(self) -> int:
        return len(self.members)

    @property
    def total_count(self) -> int:
        """Members of the whole ensemble (more than count in a part)."""
        return self.full_count if self.full_count is not None else len(self.members)

    @property
    def configs(self) -> list[Config]:
        return [m.cfg for m in self.members]

    @property
    def varied_keys(self) -> list[str]:
        """The dotted keys that differ between members (the fill seed first, when it does)."""
        keys = ["fill.seed"] if self.members_per_point > 1 else []
        return keys + [key for key, _ in self.sweep]

    @property
    def point_count(self) -> int:
        return len({m.point for m in self.members})

    def part(self, start: int, stop: int) -> Ensemble:
        """Members start..stop-1 only; ConfigError naming the range if it is not within the ensemble."""
        count = len(self.members)
        if not 0 <= start < stop <= count:
            raise ConfigError(f"--member-range {start}:{stop}: must lie within 0:{count} (the ensemble's "
                              f"{count} members), first < stop")
        return dataclasses.replace(self, members=self.members[start:stop], member_range=(start, stop),
                                   full_count=count)

    def describe(self, member: Member) -> str:
        """'member 3 (fill.seed 4, contact.friction 0.3)': what names a member in messages."""
        parts = ", ".join(f"{key} {member.overrides[key]:g}" for key in self.varied_keys)
        return f"member {member.index}" + (f" ({parts})" if parts else "")


def parse_sweep(text: str) -> tuple[str, tuple]:
    """'contact.friction=0.3,0.5' -> ('contact.friction', (0.3, 0.5)); ConfigError naming the text."""
    key, sep, values = text.partition("=")
    key = key.strip()
    if not sep or not key or not values.strip():
        raise ConfigError(f"--sweep {text!r}: write KEY=V1,V2,... (e.g. drum.rotation_rpm=2,5,20)")
    parsed = []
    for item in values.split(","):
        try:
            parsed.append(int(item) if key in INTEGER_KEYS else float(item))
        except ValueError:
            raise ConfigError(f"--sweep {text!r}: {item.strip()!r} is not a number") from None
    return key, tuple(parsed)


def parse_member_range(text: str) -> tuple[int, int]:
    """'8:16' -> (8, 16): members 8 to 15; ConfigError naming the text."""
    first, sep, stop = text.partition(":")
    try:
        if not sep:
            raise ValueError
        return int(first), int(stop)
    except ValueError:
        raise ConfigError(f"--member-range {text!r}: write FIRST:STOP, e.g. 0:32 for members 0 to 31") from None


def split_members(count: int, parts: int) -> list[tuple[int, int]]:
    """`count` members in `parts` contiguous ranges as even as can be (the first ones one longer)."""
    parts = max(1, min(parts, count))
    size, extra = divmod(count, parts)
    ranges, start = [], 0
    for k in range(parts):
        stop = start + size + (1 if k < extra else 0)
        ranges.append((start, stop))
        start = stop
    return ranges


def _member_config(base_data: dict, overrides: dict, source: str) -> Config:
    data = json.loads(json.dumps(base_data))  # a deep copy of plain data
    data.pop("ensemble", None)  # a member is one drum
    for dotted, value in overrides.items():
        section, key = dotted.split(".", 1)
        data.setdefault(section, {})[key] = value
    return config_from_dict(data, source=source)


def build_ensemble(base: Config, *, members: int | None = None, sweep=None) -> Ensemble | None:
    """The ensemble of `base`: `members` per point (default [ensemble] members) over the points of
    `sweep` (default [ensemble] sweep; a list of (dotted key, values), a later key replacing an
    earlier one's values); None for one drum and no sweep, a plain run. ConfigError names the key or
    value a member cannot take."""
    table = base.ensemble
    members = members if members is not None else (table.members if table is not None else 1)
    swept = dict((table.sweep or {}) if table is not None else {})
    for key, values in sweep or ():
        swept[key] = tuple(values)
    if members < 1:
        raise ConfigError(f"--members {members}: must be >= 1")
    if members == 1 and not swept:
        return None
    if base.is_liquid:
        raise ConfigError(f"[ensemble]: {members} members x {max(1, len(swept))} sweep keys of a liquid scene; "
                          "ensembles are of dry scenes (no [liquid] table)")
    if base.fill.from_file is not None:
        raise ConfigError(f"[fill] from_file = {base.fill.from_file!r}: an ensemble fills each member on the lattice "
                          "with its own seed; leave from_file out")
    for key, values in swept.items():
        if "." not in key or not may_vary(key):
            raise ConfigError(f"[ensemble] sweep: \"{key}\" cannot vary between members; the keys that may: "
                              f"{', '.join(VARIABLE_KEYS)}, and every [contact] key")
        if key == "fill.seed":
            raise ConfigError("[ensemble] sweep: \"fill.seed\": members set the seeds (seed, seed + 1, ...); "
                              "sweep the other keys and give [ensemble] members")
        if len(set(values)) != len(values):
            raise ConfigError(f"[ensemble] sweep: \"{key}\" = {list(values)!r} repeats a value")
    keys = list(swept)
    total = members * math.prod(len(v) for v in swept.values())
    if total > MAX_MEMBERS:
        raise ConfigError(f"[ensemble] members = {members} at {total // members} points: {total} drums, more than "
                          f"{MAX_MEMBERS} (one run holds at most that many; split the sweep over runs)")
    base_data = config_to_dict(base)
    built = []
    for point, values in enumerate(itertools.product(*(swept[key] for key in keys))):
        point_overrides = dict(zip(keys, values))
        for j in range(members):
            seed = base.fill.seed + j
            overrides = {"fill.seed": seed, **point_overrides}
            index = len(built)
            try:
                cfg = _member_config(base_data, overrides, source=f"{base.source} member {index}")
            except ConfigError as e:
                where = ", ".join(f"{k} = {v!r}" for k, v in point_overrides.items())
                raise ConfigError(f"[ensemble] the point {where}: {e}") from None
            built.append(Member(index=index, point=point, seed=seed, overrides=overrides, cfg=cfg))
    return Ensemble(base=base, members=tuple(built), sweep=tuple((k, tuple(swept[k])) for k in keys),
                    members_per_point=members)

