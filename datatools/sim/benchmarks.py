"""Named benchmarks: lists of (scenario, seed) pairs per split, with held-out splits disjoint from train.

configs/benchmarks/<name>.yaml:

    name: default
    description: ...
    splits:
      train:
        - {scenario: highway, seeds: [0, 1, 2]}          # explicit seeds
        - {scenario: merge, seeds: {start: 0, count: 20}}  # a range
      eval:
        - {scenario: highway, seeds: {start: 1000, count: 10}}
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from datatools.sim.scenarios import list_scenarios, load_scenario, scenarios_dir
from schemas.config_loader import load_yaml_with_base
from schemas.errors import DrivekitError
from schemas.paths import configs_dir


class BenchmarkError(DrivekitError):
    """A benchmark is unknown, malformed, or its splits overlap."""


@dataclass
class Benchmark:
    name: str
    splits: dict[str, list[tuple[str, int]]]
    description: str = ""
    source: str = ""
    families: dict[str, str] = field(default_factory=dict)  # scenario -> family, for grouping results

    def split(self, name: str) -> list[tuple[str, int]]:
        if name not in self.splits:
            raise BenchmarkError(f"benchmark {self.name!r} has no split {name!r} (splits: {', '.join(self.splits)})")
        return list(self.splits[name])

    def scenarios(self) -> list[str]:
        return sorted({s for pairs in self.splits.values() for s, _ in pairs})


def benchmarks_dir() -> Path:
    return configs_dir() / "benchmarks"


def list_benchmarks() -> list[str]:
    return sorted(p.stem for p in benchmarks_dir().glob("*.yaml"))


def _seeds(spec, where: str) -> list[int]:
    if isinstance(spec, int):
        return [spec]
    if isinstance(spec, list) and all(isinstance(s, int) and not isinstance(s, bool) for s in spec):
        return list(spec)
    if isinstance(spec, dict) and set(spec) <= {"start", "count"} and isinstance(spec.get("count"), int):
        start = spec.get("start", 0)
        if not isinstance(start, int) or spec["count"] < 0:
            raise BenchmarkError(f"{where}: seeds range needs integer start and count >= 0")
        return list(range(start, start + spec["count"]))
    raise BenchmarkError(f"{where}: seeds must be an int, a list of ints or {{start, count}}, got {spec!r}")


def parse_benchmark(data, name: str, source: str = "") -> Benchmark:
    if not isinstance(data, dict) or not isinstance(data.get("splits"), dict) or not data["splits"]:
        raise BenchmarkError(f"benchmark {name!r}: expected a mapping with a non-empty 'splits' mapping")
    known = set(list_scenarios())
    splits: dict[str, list[tuple[str, int]]] = {}
    owner: dict[tuple[str, int], str] = {}
    for split, entries in data["splits"].items():
        if not isinstance(entries, list):
            raise BenchmarkError(f"benchmark {name!r} split {split!r}: expected a list of {{scenario, seeds}}")
        pairs = []
        for k, e in enumerate(entries):
            where = f"benchmark {name!r} split {split!r} entry {k}"
            if not isinstance(e, dict) or "scenario" not in e or "seeds" not in e or set(e) - {"scenario", "seeds"}:
                raise BenchmarkError(f"{where}: expected {{scenario: NAME, seeds: ...}}, got {e!r}")
            scen = str(e["scenario"])
            if scen not in known:
                raise BenchmarkError(f"{where}: unknown scenario {scen!r} (no {scenarios_dir().name}/{scen}.yaml)")
            for seed in _seeds(e["seeds"], where):
                pair = (scen, int(seed))
                if pair in owner:
                    what = "twice in split" if owner[pair] == split else f"in both {owner[pair]!r} and"
                    raise BenchmarkError(f"benchmark {name!r}: ({scen}, seed {seed}) is {what} {split!r}; "
                                         "splits must be disjoint")
                owner[pair] = str(split)
                pairs.append(pair)
        splits[str(split)] = pairs
    return Benchmark(name=str(data.get("name", name)), splits=splits, description=str(data.get("description", "")),
                     source=source)


def load_benchmark(name_or_path: str | Path) -> Benchmark:
    p = Path(name_or_path)
    if p.suffix not in (".yaml", ".yml"):
        p = benchmarks_dir() / f"{name_or_path}.yaml"
    if not p.is_file():
        raise BenchmarkError(f"unknown benchmark {str(name_or_path)!r} (known: {', '.join(list_benchmarks()) or 'none'})")
    data = load_yaml_with_base(p, BenchmarkError)  # a benchmark may name a `base:` benchmark too
    bench = parse_benchmark(data, p.stem, source=str(p))
    bench.families = {s: load_scenario(s).family for s in bench.scenarios()}
    return bench
