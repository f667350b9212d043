"""Reporting of ``optical-models bench``: the error-against-time chart of a scene, the summary
table (markdown for results/bench_summary.md, and the console) of every series' most accurate
point and its cheapest point within TOLERANCE."""
from optical_models.io.imageio import save_figure

TOLERANCE = 0.01   # the summary's "cheapest point within 1%" column

STYLE = {"physics": "o-", "volpath": "s--", "cheaper rung": "x:"}


def chart(result, path):
    """Log-log error against warm time, one line per series, reference noise as dotted lines."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(8.5, 5.6))
    for s in result["series"]:
        pts = [q for q in s["points"] if "time_s" in q and q["rel_l2"] > 0]
        if pts:
            line, = ax.loglog([q["time_s"] for q in pts], [q["rel_l2"] for q in pts], STYLE[s["role"]],
                              label="%s [%s]" % (s["label"], s["knob"]), ms=4)
            last = pts[-1]
            ax.annotate("%g" % last["knob"], (last["time_s"], last["rel_l2"]), fontsize=6,
                        color=line.get_color(), xytext=(3, 2), textcoords="offset points")
    fp = result["references"]["footprint"]
    ax.axhline(fp["noise_rel_l2"], color="grey", ls=":", lw=1)
    ax.annotate("footprint reference noise (%s %d spp)" % (fp["model"], fp["spp"]),
                (ax.get_xlim()[0], fp["noise_rel_l2"]), fontsize=6, color="grey", xytext=(2, 2),
                textcoords="offset points")
    if "point" in result["references"]:
        pr = result["references"]["point"]
        ax.axhline(pr["rel_l2_to_check"] / 3, color="k", ls=":", lw=0.8)
        ax.annotate("point reference error estimate", (ax.get_xlim()[0], pr["rel_l2_to_check"] / 3),
                    fontsize=6, xytext=(2, 2), textcoords="offset points")
    ax.set_xlabel("warm render time [s] (compile excluded)")
    ax.set_ylabel("relative L2 error vs converged reference")
    skipped = "; ".join("%s: not applicable (%s)" % kv for kv in result["skipped"].items())
    ax.set_title("%s, %dx%d: %s\n%s %s%s" % (result["scene"], result["sizes"][0], result["sizes"][1],
                                              result["description"], result["date"], result["machine"][:40],
                                              ("\n" + skipped) if skipped else ""), fontsize=7)
    ax.grid(True, which="both", lw=0.3, alpha=0.5)
    ax.legend(fontsize=6, loc="best")
    fig.tight_layout()
    save_figure(fig, path, dpi=110)


def summary_rows(result):
    """Per series: its most accurate point and its cheapest point within TOLERANCE (or None)."""
    rows = []
    for s in result["series"]:
        pts = [q for q in s["points"] if "time_s" in q]
        if not pts:
            rows.append((result["scene"], s, None, None))
            continue
        best = min(pts, key=lambda q: q["rel_l2"])
        ok = [q for q in pts if q["rel_l2"] <= TOLERANCE]
        rows.append((result["scene"], s, best, min(ok, key=lambda q: q["time_s"]) if ok else None))
    return rows


def _knob(s, q):
    """The point's knob (and spp when fixed > 1); a grid solver's solve time, which the warm time
    excludes (the solution is cached per scene), and dvr_auto's choice."""
    if q is None:
        return "-"
    text = ("%s=%.3g" % (s["knob"], q["knob"])) + ("" if s["knob"] == "spp" or q["spp"] == 1 else
                                                   ", spp=%d" % q["spp"])
    if "solve_s" in q:
        text += " (+ solve %.3g s)" % q["solve_s"]
    if "choice" in q:
        text += " (chose %s)" % q["choice"].split()[2]
    return text


def summary_markdown(results):
    lines = ["Error = relative L2 against a converged reference of each scene's physics; times are warm "
             "(compile excluded). Measured %s on %s (%d CPUs), variant %s, commit %s, %dx%d pixels; "
             "1-minute load average %.1f-%.1f (a shared machine: absolute times are inflated)."
             % (results[0]["date"], results[0]["machine"], results[0]["cpus"], results[0]["variant"],
                results[0]["git_commit"][:12], results[0]["sizes"][0], results[0]["sizes"][1],
                min(r["loadavg_start"][0] for r in results), max(r["loadavg_end"][0] for r in results)), "",
             "| scene | model | role | knob (most accurate point) | time [s] | error | cheapest point "
             "within 1%: knob, time |",
             "|---|---|---|---|---|---|---|"]
    for r in results:
        for scene, s, best, ok in summary_rows(r):
            if best is None:
                lines.append("| %s | %s | %s | failed | - | - | - |" % (scene, s["label"], s["role"]))
                continue
            lines.append("| %s | %s | %s | %s | %.3g | %.2e | %s |" % (
                scene, s["label"], s["role"], _knob(s, best), best["time_s"], best["rel_l2"],
                "%s, %.3g s" % (_knob(s, ok), ok["time_s"]) if ok else "-"))
        for model, why in r["skipped"].items():
            lines.append("| %s | %s | - | not applicable: %s | - | - | - |" % (r["scene"], model, why))
    return "\n".join(lines) + "\n"


def print_summary(results, log=print):
    log("\n%-15s %-38s %-22s %9s %10s  %s" % ("scene", "model", "most accurate", "time s", "error",
                                              "cheapest <= 1%"))
    for r in results:
        for scene, s, best, ok in summary_rows(r):
            if best is None:
                log("%-15s %-38s failed" % (scene, s["label"]))
                continue
            log("%-15s %-38s %-22s %9.3f %10.2e  %s" % (scene, s["label"], _knob(s, best), best["time_s"],
                                                        best["rel_l2"],
                                                        "%s (%.3f s)" % (_knob(s, ok), ok["time_s"]) if ok else "-"))
