"""Print the validation curves (fixed validation patches) from runs/<name>-history.csv as markdown tables.

    python3 models/experiments/summarize.py                    # the single-scale base runs (dgcnn, ga)
    python3 models/experiments/summarize.py --runs ga-ms ga-ms2 dgcnn-ms dgcnn-ms2 --every 200
                                                            # fine-tunes, with the 0.5 h noisy patches' columns
"""
import argparse
import csv
import os

RUNS = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "training", "runs")


def rows(name):
    with open(os.path.join(RUNS, f"{name}-history.csv")) as fh:
        return [r for r in csv.DictReader(fh) if r.get("val_ang")]


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", nargs="+", default=["dgcnn", "ga"])
    ap.add_argument("--every", type=int, default=400, help="print every this many steps, and the last row")
    a = ap.parse_args(argv)
    noisy = any(r.get("noisy_ang") for name in a.runs if os.path.exists(os.path.join(RUNS, f"{name}-history.csv"))
                for r in rows(name))
    head = "| run | step | wall s | val ang. loss | PCA on same patches | val ang. loss sharp | val BCE | val bal. acc |"
    rule = "|---|---|---|---|---|---|---|---|"
    if noisy:
        head += " noisy ang. loss | noisy PCA | noisy bal. acc |"
        rule += "---|---|---|"
    else:
        head = head.replace("| wall s |", "| wall s | data |")
        rule += "---|"
    print(head)
    print(rule)
    for name in a.runs:
        if not os.path.exists(os.path.join(RUNS, f"{name}-history.csv")):
            continue
        rs = rows(name)
        for r in rs:
            if int(r["step"]) % a.every == 0 or r is rs[-1]:
                cells = [name, r["step"], f"{float(r['wall_s']):.0f}"]
                if not noisy:
                    cells.append(r["data"])
                cells += [f"{float(r[k]):.4f}" for k in ("val_ang", "val_ang_pca", "val_ang_sharp", "val_bce", "val_balacc")]
                if noisy:
                    cells += [f"{float(r[k]):.4f}" if r.get(k) else "" for k in ("noisy_ang", "noisy_ang_pca", "noisy_balacc")]
                print("| " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
