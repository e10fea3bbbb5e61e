"""The likelihood diagnostic: does the truth outscore the tracker's own estimate?

Per frame, each likelihood term is scored at the true pose and at the estimate (and the
factor's best particle's similarity is read from the track's info). Where the truth scores
lower, the likelihood failed (the search found what it was asked for); where it scores
higher, the search did. Reported per term and motion class: the share of frames where the
truth wins (for a penalty: scores lower), and the mean scores.

    python benchmarks/likelihood.py                  # the realistic suite, one view
    python benchmarks/likelihood.py --views 3 --paper  # the seed's likelihood, three views
"""

from __future__ import annotations

import argparse
import ast

import numpy as np
import suite

import hjm_jax as hjm
from hjm_jax.tracking.diagnose import term_scores


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    suite.add_arguments(p)
    p.add_argument("--paper", action="store_true", help="the seed's likelihood and estimate")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="a Settings field (Python literal), e.g. --set layers=3",
    )
    args = p.parse_args(argv)
    settings = hjm.Settings.paper() if args.paper else hjm.Settings()
    for item in args.set:
        field, value = item.split("=", 1)
        settings = settings.replace(**{field: ast.literal_eval(value)})
    paths = suite.from_arguments(args)
    by_class: dict[str, dict[str, list]] = {}
    kinds = {t.name: t.kind for t in settings.likelihood.terms}
    for path in paths:
        seq = hjm.load_sequence(path)
        track = hjm.track(seq, settings=settings)
        names, scores = term_scores(
            seq, {"truth": seq.truth, "estimate": track.joints}, settings=settings
        )
        rows = by_class.setdefault(suite.motion_of(path), {})
        for i, name in enumerate(names):
            truth, est = scores["truth"][1:, i], scores["estimate"][1:, i]
            wins = truth < est if kinds[name] == "penalty" else truth > est
            rows.setdefault(name, []).append((wins.mean(), truth.mean(), est.mean()))
    print(
        f"\n{'paper' if args.paper else 'default'} likelihood, {args.views} view(s): share of frames where the truth wins (mean score truth / estimate)\n"
    )
    names = list(next(iter(by_class.values())))
    print("| motion | " + " | ".join(names) + " |")
    print("|---" * (len(names) + 1) + "|")
    for motion, rows in by_class.items():
        cells = []
        for n in names:
            r = np.array(rows[n])
            cells.append(
                f"{100 * r[:, 0].mean():.0f} % ({r[:, 1].mean():.2f} / {r[:, 2].mean():.2f})"
            )
        print(f"| {motion} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
