"""Where the compute warpgroups of the Mosaic GPU forward kernel stall, from Nsight Compute's
per-instruction warp-stall samples (`ncu --import R --page source --csv --print-source sass`,
as `tools/gpu_run.sh ncu` writes them, xz-compressed or not).

    python3 tools/ncu_sass_summary.py sass-TAG.csv[.xz] ...

The compute path is the code before the memory warpgroup's `USETMAXREG.DEALLOC`. Its samples
are split by what the warp waits at: a wgmma wait (`WARPGROUP.DEPBAR`), an mbarrier wait
loop (the branch after a `SYNCS` try-wait), the MUFU, the wgmma issue, the rest.
"""

import collections
import csv
import lzma
import sys


def summary(path):
    opener = lzma.open if path.endswith(".xz") else open
    with opener(path, "rt") as f:
        rows = list(csv.reader(f))
    hdr = next(r for r in rows if "Source" in r)
    data = rows[rows.index(hdr) + 1 :]
    i_src, i_s = hdr.index("Source"), hdr.index("Warp Stall Sampling (All Samples)")
    cut = next((k for k, r in enumerate(data) if "USETMAXREG.DEALLOC" in r[i_src]), len(data))
    comp = data[:cut]
    cats = collections.Counter()
    for k, r in enumerate(comp):
        s, t = int(r[i_s] or 0), r[i_src].strip()
        if "DEPBAR" in t:
            c = "wgmma wait"
        elif "BRA" in t and any("SYNCS" in comp[k - d][i_src] for d in range(1, 4) if k >= d):
            c = "mbarrier wait"
        elif "MUFU" in t:
            c = "MUFU"
        elif "HGMMA" in t or "WARPGROUP.ARRIVE" in t:
            c = "wgmma issue"
        else:
            c = "other"
        cats[c] += s
    total = sum(cats.values())
    return total, {c: 100.0 * v / total for c, v in cats.most_common()}


def main():
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    for p in sys.argv[1:]:
        try:
            total, share = summary(p)
        except (OSError, ValueError, StopIteration, lzma.LZMAError) as e:
            sys.exit(f"ncu_sass_summary: error: {p}: not a readable ncu source-page CSV ({e})")
        parts = ", ".join(f"{c} {v:.1f} %" for c, v in share.items())
        print(f"{p}: {total} samples on the compute path: {parts}")


if __name__ == "__main__":
    main()
