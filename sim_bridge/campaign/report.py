"""``fts-campaign report DIR``: what a campaign found, as DIR/report/report.md and report.html with
PNG plots.

The headline is the separation-violation rate (true separation < d_m) with its exact one-sided 95%
Clopper-Pearson upper bound (``clopper_pearson_upper``), over all scenarios and over those inside
the guarantee's conditions (``accepted``: the check found nothing). Then counts per family, the
distributions (min separation / d_m, time to goal, final error), the non-arrivals and the
worst scenarios, each with a command that replays it.
"""

from __future__ import annotations

import html
import json
import math
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .generate import generate, scenario_yaml
from .runner import campaign_from_dir
from .store import Store


def _log_binom_cdf(k: int, n: int, p: float) -> float:
    """log P(X <= k), X ~ Binomial(n, p), summed in log space (exact, no approximation)."""
    if p <= 0.0:
        return 0.0
    if p >= 1.0:
        return 0.0 if k >= n else -math.inf
    lp, lq = math.log(p), math.log1p(-p)
    lgn = math.lgamma(n + 1)
    terms = [
        lgn - math.lgamma(i + 1) - math.lgamma(n - i + 1) + i * lp + (n - i) * lq
        for i in range(k + 1)
    ]
    top = max(terms)
    return top + math.log(sum(math.exp(t - top) for t in terms))


def clopper_pearson_upper(k: int, n: int, confidence: float = 0.95) -> float:
    """Exact one-sided upper confidence bound on a binomial rate after k events in n trials:
    the p at which P(X <= k | n, p) = 1 - confidence (Clopper & Pearson 1934), by bisection
    (the CDF falls monotonically in p). 0 in n gives 1 - (1 - confidence)^(1/n) (0 in 10,000:
    2.995e-4, the "rule of three" 3/n)."""
    if not (0 <= k <= n and n > 0):
        raise ValueError(f"need 0 <= k <= n, n > 0; got k={k}, n={n}")
    if k == n:
        return 1.0
    target = math.log(1.0 - confidence)
    lo, hi = k / n, 1.0
    for _ in range(200):
        mid = (lo + hi) / 2.0
        if _log_binom_cdf(k, n, mid) > target:
            lo = mid
        else:
            hi = mid
        if hi - lo < 1e-15:
            break
    return hi


def sci(x: float) -> str:
    """3.0e-4, not Python's 3.0e-04."""
    m, _, e = f"{x:.1e}".partition("e")
    return f"{m}e{int(e)}"


def rate_text(k: int, n: int) -> str:
    """'0/10000 (< 3.0e-4)' or '3/1000 = 3.0e-3 (95% upper bound 8.7e-3)'."""
    if n == 0:
        return "no scenarios"
    ub = clopper_pearson_upper(k, n)
    if k == 0:
        return f"0/{n} (< {sci(ub)} at 95%)"
    return f"{k}/{n} = {sci(k / n)} (95% upper bound {sci(ub)})"


@dataclass
class Doc:
    """A report as blocks, written as markdown and as HTML."""

    blocks: list[tuple[str, Any]] = field(default_factory=list)

    def h(self, text: str, level: int = 2) -> None:
        self.blocks.append(("h", (level, text)))

    def p(self, text: str) -> None:
        self.blocks.append(("p", text))

    def code(self, text: str) -> None:
        self.blocks.append(("code", text))

    def table(self, head: Sequence[str], rows: Sequence[Sequence[Any]]) -> None:
        self.blocks.append(("table", (list(head), [list(map(str, r)) for r in rows])))

    def img(self, path: str, alt: str) -> None:
        self.blocks.append(("img", (path, alt)))

    def markdown(self) -> str:
        out: list[str] = []
        for kind, v in self.blocks:
            if kind == "h":
                out.append("#" * v[0] + " " + v[1])
            elif kind == "p":
                out.append(v)
            elif kind == "code":
                out.append("```\n" + v + "\n```")
            elif kind == "table":
                head, rows = v
                out.append("| " + " | ".join(head) + " |")
                out.append("|" + "---|" * len(head))
                out.extend("| " + " | ".join(c.replace("|", "\\|") for c in r) + " |" for r in rows)
            elif kind == "img":
                out.append(f"![{v[1]}]({v[0]})")
            out.append("")
        return "\n".join(out)

    def html(self, title: str) -> str:
        e = html.escape
        out = [f"<!doctype html><html><head><meta charset='utf-8'><title>{e(title)}</title>",
               "<style>body{font-family:sans-serif;max-width:70em;margin:auto}"
               "table{border-collapse:collapse}td,th{border:1px solid #ccc;padding:2px 6px}"
               "pre{background:#f4f4f4;padding:6px;overflow-x:auto}</style></head><body>"]  # fmt: skip
        for kind, v in self.blocks:
            if kind == "h":
                out.append(f"<h{v[0]}>{e(v[1])}</h{v[0]}>")
            elif kind == "p":
                out.append(f"<p>{e(v)}</p>")
            elif kind == "code":
                out.append(f"<pre>{e(v)}</pre>")
            elif kind == "table":
                head, rows = v
                out.append("<table><tr>" + "".join(f"<th>{e(h)}</th>" for h in head) + "</tr>")
                out.extend("<tr>" + "".join(f"<td>{e(c)}</td>" for c in r) + "</tr>" for r in rows)
                out.append("</table>")
            elif kind == "img":
                out.append(f"<p><img src='{e(v[0])}' alt='{e(v[1])}' style='max-width:100%'></p>")
        out.append("</body></html>")
        return "\n".join(out)


def _json_list(v: Any) -> list[Any]:
    if v is None:
        return []
    out = json.loads(v)
    return out if isinstance(out, list) else []


def _plots(rows: list[dict[str, Any]], out: Path) -> list[tuple[str, str]]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    made: list[tuple[str, str]] = []
    ratios = np.array([r["sep_ratio"] for r in rows if r.get("sep_ratio") is not None], float)
    fig, ax = plt.subplots(figsize=(6, 3.5))
    if ratios.size:
        ax.hist(np.minimum(ratios, 30.0), bins=60, color="tab:blue")
    ax.axvline(1.0, color="tab:red", lw=1.5, label="d_m")
    ax.set_xlabel("min true separation / d_m (clipped at 30)")
    ax.set_ylabel("scenarios")
    ax.set_title(f"closest approach ({ratios.size} scenarios with a pair within R_c)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "min_separation.png", dpi=110)
    plt.close(fig)
    made.append(("min_separation.png", "min separation / d_m histogram"))

    ttg = [t for r in rows for t in _json_list(r.get("m_time_to_goal_s"))]
    reached = np.sort(np.array([t for t in ttg if t is not None], float))
    err = np.sort(
        np.array(
            [e for r in rows for e in _json_list(r.get("m_final_goal_error_m")) if e is not None],
            float,
        )
    )
    tol = [
        float(r["m_reach_tolerance_m"]) for r in rows if r.get("m_reach_tolerance_m") is not None
    ]
    for name, data, xlabel, title, logx, line in (
        ("time_to_goal.png", reached, "time to goal [s]",
         f"time to goal, CDF over agents ({len(ttg) - reached.size} not arrived)", False, None),
        ("final_error.png", np.maximum(err, 1e-6), "final goal error [m] (floored at 1e-6)",
         "final goal error, CDF over agents", True, (max(tol) if tol else None)),
    ):  # fmt: skip
        fig, ax = plt.subplots(figsize=(6, 3.5))
        if data.size:
            ax.step(data, np.arange(1, data.size + 1) / max(len(ttg), data.size, 1), where="post")
        if line is not None:
            ax.axvline(line, color="tab:red", lw=1.0, label=f"tolerance {line:g} m")
            ax.legend()
        if logx and data.size:
            ax.set_xscale("log")
        ax.set_xlabel(xlabel)
        ax.set_ylabel("fraction of agents")
        ax.set_ylim(0, 1.02)
        ax.set_title(title)
        fig.tight_layout()
        fig.savefig(out / name, dpi=110)
        plt.close(fig)
        made.append((name, title))
    return made


def build_report(out_dir: Path, worst: int = 10, plots: bool = True) -> Path:
    """Write DIR/report/{report.md, report.html, *.png, worst/*.yaml}; returns report.md."""
    c = campaign_from_dir(out_dir)
    with Store(out_dir / "results.sqlite") as st:
        rows = st.rows(c.spec_hash)
    rep = out_dir / "report"
    (rep / "worst").mkdir(parents=True, exist_ok=True)
    n = len(rows)
    viol = [r for r in rows if r["status"] == "violation"]
    late = [r for r in rows if r["status"] == "not_arrived"]
    exc = [r for r in rows if r["status"] == "exception"]
    acc = [r for r in rows if r["accepted"] == 1]
    acc_v = [r for r in acc if r["status"] == "violation"]
    doc = Doc()
    doc.h(f"Campaign {c.spec.name}", 1)
    doc.p(f"Spec {c.path} (hash {c.spec_hash}), seed {c.spec.seed}: {n} of {c.spec.scenarios} "
          f"scenarios stored. {c.spec.description}".strip())  # fmt: skip
    doc.h("Headline")
    doc.table(
        ["measure", "scenarios", "result"],
        [
            ["separation violations (true min separation < d_m), all", n, rate_text(len(viol), n)],
            ["... inside the guarantee's conditions (check found nothing)", len(acc),
             rate_text(len(acc_v), len(acc))],
            ["scenarios with an agent not arrived (within tolerance, held)", n, rate_text(len(late), n)],
            ["exceptions", n, rate_text(len(exc), n)],
        ],
    )  # fmt: skip
    doc.p("Bounds: exact one-sided 95% Clopper-Pearson upper bounds on the rate per scenario, for "
          "scenarios drawn like these (see docs/campaigns.md for what they do not say). "
          "A scenario that violates separation and also leaves an agent short counts as a "
          "violation.")  # fmt: skip
    doc.h("Per family")
    fam_rows = []
    for f in c.spec.families:
        fr = [r for r in rows if r["family"] == f.name]
        if not fr:
            continue
        st_count = Counter(r["status"] for r in fr)
        det = [r["break_detected"] for r in fr if r["break_detected"] is not None]
        fam_rows.append([
            f.name, f.breaks or "-", len(fr), sum(r["accepted"] == 1 for r in fr),
            rate_text(st_count["violation"], len(fr)), st_count["not_arrived"],
            st_count["exception"],
            f"{sum(det)}/{len(det)}" if det else "-",
            f"{min((r['sep_ratio'] for r in fr if r['sep_ratio'] is not None), default=math.nan):.3g}",
        ])  # fmt: skip
    doc.table(
        ["family", "breaks", "n", "accepted", "violations", "not arrived", "exceptions",
         "check saw the break", "min sep / d_m"],
        fam_rows,
    )  # fmt: skip
    found = Counter(v.split(":")[0] for r in rows for v in _json_list(r["violations"]))
    if found:
        doc.h("What the assumption check found")
        doc.table(["finding", "scenarios"], sorted(found.items(), key=lambda kv: -kv[1]))
    if plots and rows:
        doc.h("Distributions")
        for name, alt in _plots(rows, rep):
            doc.img(name, alt)

    def replay(r: dict[str, Any]) -> str:
        if r.get("scenario_file"):
            path = out_dir / r["scenario_file"]
        else:
            path = rep / "worst" / f"{int(r['idx']):07d}.yaml"
            g = generate(c, int(r["idx"]))
            if g.seed != r["seed"]:
                raise RuntimeError(f"scenario {r['idx']} regenerates with another seed")
            path.write_text(
                scenario_yaml(g.scenario, header=f"Campaign {c.spec.name} scenario {r['idx']}")
            )
        return f"fts-scenario run {path} --out replay-{r['idx']} --no-gif"

    ranked = sorted((r for r in rows if r["sep_ratio"] is not None), key=lambda r: r["sep_ratio"])
    doc.h(f"Closest {min(worst, len(ranked))} scenarios")
    doc.table(
        ["index", "family", "seed", "status", "min sep / d_m", "accepted", "replay"],
        [[r["idx"], r["family"], r["seed"], r["status"], f"{r['sep_ratio']:.4g}", r["accepted"],
          f"`{replay(r)}`"] for r in ranked[:worst]],
    )  # fmt: skip
    if late:
        doc.h(f"Not arrived ({len(late)})")
        lrows = []
        for r in late[: max(worst, 50)]:
            reached = _json_list(r.get("m_reached"))
            errs = _json_list(r.get("m_final_goal_error_m"))
            short = [f"a{i} ({errs[i]:.3g} m)" for i, ok in enumerate(reached) if not ok]
            lrows.append([r["idx"], r["family"], r["seed"], ", ".join(short),
                          f"{r.get('m_sim_time_s')}", r["accepted"], f"`{replay(r)}`"])  # fmt: skip
        doc.table(["index", "family", "seed", "agents short (final error)", "sim time [s]",
                   "accepted", "replay"], lrows)  # fmt: skip
    if exc:
        doc.h(f"Exceptions ({len(exc)})")
        doc.table(["index", "family", "seed", "error"],
                  [[r["idx"], r["family"], r["seed"], r["error"]] for r in exc[:50]])  # fmt: skip
    walls = [float(r["wall_time_s"]) for r in rows if r.get("wall_time_s") is not None]
    cpus = [float(r["cpu_time_s"]) for r in rows if r.get("cpu_time_s") is not None]
    workers = len({r["worker"] for r in rows})
    if walls:
        doc.h("Cost")
        doc.p(f"{sum(walls):.0f} worker-seconds over {workers} worker processes; "
              f"{sum(walls) / len(walls):.2f} s per scenario on average, "
              f"{max(walls):.1f} s at most; CPU {sum(cpus):.0f} s "
              f"({sum(cpus) / max(len(cpus), 1):.2f} s per scenario).")  # fmt: skip
    md = rep / "report.md"
    md.write_text(doc.markdown(), encoding="utf-8")
    (rep / "report.html").write_text(doc.html(f"Campaign {c.spec.name}"), encoding="utf-8")
    return md
