"""Retrieval benchmarks: top-1 latency against the size of the experience base, and the paper's Figure 5a.

    python -m bench.retrieval                                   # latency table -> runs/bench/retrieval.{json,csv}
    python -m bench.retrieval --real-scenes DIR --queries DIR   # also Figure 5a -> runs/bench/figure_5a.{png,json,csv}

The latency part uses synthetic features (`synthetic_features`): only the index's arithmetic is measured, which does
not depend on what the features mean. Figure 5a needs real scenes (directories of `pickbrain.scene/1` JSON files).
"""
from __future__ import annotations

import argparse
import csv
import json
import os
import platform
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from service.experience.similarity import FeatureIndex, SimilarityWeights
from service.scene.features import SceneFeatures

SIZES = (10**3, 10**4, 10**5, 10**6)
STRONG, MIDDLE = 0.8, 0.5
"""Similarity classes of the paper's §4.2: strong > 0.8, middle in (0.5, 0.8], weak <= 0.5."""
_BUILD_CHUNK = 100_000
_GRID = np.zeros((16, 16), np.uint8)


def _unit_rows(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def synthetic_features(n: int, rng: np.random.Generator) -> list[SceneFeatures]:
    """n plausible scene features: log-scaled Hu moments of the fixture scene's magnitude (|h| up to ~3), hanging
    peduncles (v_b1 mostly down), rising main branches, sparse obstacles. The grid is one shared empty array:
    retrieval never reads it."""
    hu = rng.normal(0.0, 1.5, (n, 7))
    v_b1 = _unit_rows(0.6 * rng.standard_normal((n, 3)) + [0.0, 0.0, -1.0])
    v_b2 = _unit_rows(0.8 * rng.standard_normal((n, 3)) + [0.0, 0.0, 1.0])
    p_obs = rng.beta(2.0, 8.0, n)
    return [SceneFeatures(p_obs=float(p_obs[i]), grid=_GRID, d_ave=3.0, hu=hu[i], v_b1=v_b1[i], v_b2=v_b2[i],
                          is_complex=bool(p_obs[i] > 0.2)) for i in range(n)]


@dataclass(frozen=True)
class RetrievalTiming:
    n: int
    build_s: float
    """Time of `FeatureIndex.add_many` over all n experiences (features -> rows), excluding making the features."""
    top1_p50_ms: float
    top1_p99_ms: float
    top10_p50_ms: float
    matrix_mb: float
    """Bytes of the n live (n, 14) rows; the buffer may hold up to twice as many."""
    queries: int


def time_retrieval(n: int, n_queries: int, seed: int = 0) -> RetrievalTiming:
    rng = np.random.default_rng(seed)
    index = FeatureIndex(capacity=n)
    build_s = 0.0
    for start in range(0, n, _BUILD_CHUNK):
        chunk = synthetic_features(min(_BUILD_CHUNK, n - start), rng)
        t0 = time.perf_counter()
        index.add_many([f"exp-{i}" for i in range(start, start + len(chunk))], chunk)
        build_s += time.perf_counter() - t0
    queries = synthetic_features(n_queries, rng)
    index.top_k(queries[0], 1)

    def latencies_ms(k: int) -> np.ndarray:
        out = np.empty(n_queries)
        for i, q in enumerate(queries):
            t0 = time.perf_counter()
            index.top_k(q, k)
            out[i] = 1e3 * (time.perf_counter() - t0)
        return out

    top1, top10 = latencies_ms(1), latencies_ms(10)
    return RetrievalTiming(n=n, build_s=build_s, top1_p50_ms=float(np.percentile(top1, 50)),
                           top1_p99_ms=float(np.percentile(top1, 99)), top10_p50_ms=float(np.percentile(top10, 50)),
                           matrix_mb=index.matrix.nbytes / 2**20, queries=n_queries)


def _write_table(rows: list[dict], out: Path, stem: str, meta: dict) -> None:
    out.mkdir(parents=True, exist_ok=True)
    (out / f"{stem}.json").write_text(json.dumps({**meta, "rows": rows}, indent=2) + "\n")
    with open(out / f"{stem}.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)


def _print_table(rows: list[dict]) -> None:
    keys = list(rows[0])
    cells = [[f"{r[k]:.4g}" if isinstance(r[k], float) else str(r[k]) for k in keys] for r in rows]
    widths = [max(len(k), *(len(c[i]) for c in cells)) for i, k in enumerate(keys)]
    print("  ".join(k.rjust(w) for k, w in zip(keys, widths)))
    for c in cells:
        print("  ".join(v.rjust(w) for v, w in zip(c, widths)))


def _environment() -> dict:
    # BLAS threading and other load on the machine move the mat-vec's latency more than the code does.
    return {"python": platform.python_version(), "numpy": np.__version__, "machine": platform.machine(),
            "cpus": os.cpu_count(), "load_average_1min": os.getloadavg()[0], "dtype": "float32",
            "OPENBLAS_NUM_THREADS": os.environ.get("OPENBLAS_NUM_THREADS")}


# --- Figure 5a: retrieval quality against the size of a real experience base -------------------------------------


@dataclass(frozen=True)
class BaseSizeQuality:
    n: int
    strong_share: float
    """Share of the base with similarity > 0.8 to the query, averaged over queries."""
    middle_share: float
    weak_share: float
    best_similarity: float
    """Similarity of the most similar experience, averaged over queries."""


def figure_5a(real_features: Sequence[SceneFeatures], query_features: Sequence[SceneFeatures], out_dir: str | Path,
              sizes: Sequence[int] | None = None, weights: SimilarityWeights = SimilarityWeights(),
              seed: int = 0) -> list[BaseSizeQuality]:
    """Paper Figure 5a: for bases made of the first n of a seeded shuffle of `real_features` (so each base contains
    the smaller ones, like a growing library), the shares of strong / middle / weak experiences and the best
    similarity, averaged over the queries. Writes figure_5a.png (bars: shares, line: best similarity), .json, .csv.
    sizes default to steps of 50 (the paper's 0..500 grid) or a tenth of the base when it has under 500 scenes."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n_real = len(real_features)
    if n_real == 0 or not query_features:
        raise ValueError("figure_5a: needs at least one real scene and one query scene")
    if sizes is None:
        step = 50 if n_real >= 500 else max(1, n_real // 10)
        sizes = sorted({*range(step, n_real + 1, step), n_real})
    order = np.random.default_rng(seed).permutation(n_real)
    index = FeatureIndex(weights, dtype=np.float64, capacity=n_real)
    index.add_many([str(i) for i in order], [real_features[i] for i in order])
    sims = np.stack([index.similarities(q) for q in query_features])
    result = []
    for n in sizes:
        s = sims[:, :n]
        strong, middle = np.mean(s > STRONG, axis=1), np.mean((s > MIDDLE) & (s <= STRONG), axis=1)
        result.append(BaseSizeQuality(n=int(n), strong_share=float(strong.mean()), middle_share=float(middle.mean()),
                                      weak_share=float(1.0 - strong.mean() - middle.mean()),
                                      best_similarity=float(s.max(axis=1).mean())))

    out = Path(out_dir)
    rows = [asdict(r) for r in result]
    _write_table(rows, out, "figure_5a", {"real_scenes": n_real, "queries": len(query_features),
                                          "weights": asdict(weights), "seed": seed})
    x = np.arange(len(result))
    weak, middle, strong = (np.array([getattr(r, f) for r in result]) for f in ("weak_share", "middle_share",
                                                                                "strong_share"))
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.bar(x, weak, color="0.7", label="weak (<= 0.5)")
    ax.bar(x, middle, bottom=weak, color="#9fd59b", label="middle (0.5-0.8)")
    ax.bar(x, strong, bottom=weak + middle, color="#1b7a3a", label="strong (> 0.8)")
    ax.plot(x, [r.best_similarity for r in result], "o-", color="k", label="best similarity")
    ax.set_xticks(x, [str(r.n) for r in result])
    ax.set_xlabel("experiences in the base")
    ax.set_ylabel("share of experiences / similarity")
    ax.set_ylim(0.0, 1.05)
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.18), ncol=4, fontsize=8, frameon=False)
    fig.tight_layout()
    fig.savefig(out / "figure_5a.png", dpi=150)
    plt.close(fig)
    return result


def _scene_features(directory: str) -> list[SceneFeatures]:
    from service.scene.features import compute_features
    from service.scene.models import load_scene

    paths = sorted(Path(directory).glob("*.json"))
    if not paths:
        raise SystemExit(f"no scene JSON files in {directory}")
    return [compute_features(load_scene(str(p))) for p in paths]


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m bench.retrieval", description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=list(SIZES))
    parser.add_argument("--n-queries", type=int, default=200)
    parser.add_argument("--out", default="runs/bench")
    parser.add_argument("--real-scenes", help="directory of scene JSON files forming the experience base (Fig. 5a)")
    parser.add_argument("--queries", help="directory of scene JSON files used as queries (Fig. 5a)")
    args = parser.parse_args(argv)
    if (args.real_scenes is None) != (args.queries is None):
        parser.error("--real-scenes and --queries go together")

    rows = [asdict(time_retrieval(n, args.n_queries)) for n in args.sizes]
    _print_table(rows)
    _write_table(rows, Path(args.out), "retrieval", {"environment": _environment()})
    if args.real_scenes:
        quality = figure_5a(_scene_features(args.real_scenes), _scene_features(args.queries), args.out)
        _print_table([asdict(r) for r in quality])
    print(f"written under {args.out}/")


if __name__ == "__main__":
    main()
