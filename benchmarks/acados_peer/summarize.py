"""Markdown table of the acados_rti.py JSON outputs (any Python): python3 summarize.py data/acados_*.json"""

import json
import sys
from pathlib import Path

print("| file | ref | N | QP route | warm | solve() us | step us | qp it | ibvs us | solve/ibvs | step/ibvs "
      "| vservo rti/ibvs | u0 diff, same lin. | u0 diff, tracking |")
print("|" + "---|" * 14)
for f in sys.argv[1:]:
    for r in json.loads(Path(f).read_text()):
        ib = r["ibvs_median_us(export)"]
        if "error" in r:
            print(f"| {Path(f).stem} | {r['reference']} | {r['N']} | {r['qp']} | | failed: {r['error'][:60]} |"
                  + " |" * 8)
            continue
        print(f"| {Path(f).stem} | {r['reference']} | {r['N']} | {r['qp']} | {r['warm']} | {r['solve_median_us']:.0f} "
              f"| {r['step_median_us']:.0f} | {r['qp_iter_median']:.0f} | {ib:.1f} | {r['solve_median_us'] / ib:.1f} "
              f"| {r['step_median_us'] / ib:.1f} | {r['vservo_rti_median_us(export)'] / ib:.1f} "
              f"| {r['u0_maxdiff_same_linearisation']:.1e} | {r['u0_maxdiff_tracking']:.1e} |")
