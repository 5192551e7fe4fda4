"""Print the validation curve (fixed validation patches) from runs/<arch>-history.csv as a markdown table.

    python3 models/training/summarize.py
"""
import csv
import os

RUNS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "runs")


def rows(arch):
    with open(os.path.join(RUNS, f"{arch}-history.csv")) as fh:
        return [r for r in csv.DictReader(fh) if r.get("val_ang")]


def main():
    print("| arch | step | wall s | data | val ang. loss | PCA on same patches | val ang. loss sharp | val BCE | val bal. acc |")
    print("|---|---|---|---|---|---|---|---|---|")
    for arch in ("dgcnn", "ga"):
        if not os.path.exists(os.path.join(RUNS, f"{arch}-history.csv")):
            continue
        rs = rows(arch)
        for r in rs:
            if int(r["step"]) % 400 == 0 or r is rs[-1]:
                print(f"| {arch} | {r['step']} | {float(r['wall_s']):.0f} | {r['data']} | {float(r['val_ang']):.4f} | "
                      f"{float(r['val_ang_pca']):.4f} | {float(r['val_ang_sharp']):.4f} | {float(r['val_bce']):.4f} | "
                      f"{float(r['val_balacc']):.4f} |")


if __name__ == "__main__":
    main()
