"""Probe: object / table depth and flow ratio at t+2 from world.json files given as label=path."""
import json, sys
for arg in sys.argv[1:]:
    label, path = arg.split("=")
    r = json.load(open(path))["rows"]; c, f = r[0], r[1]
    print(f"{label}: {c['depth L1 object (cm)']:.2f} / {c['depth L1 table (cm)']:.2f}, "
          f"{f['flow EPE (cm)'] / f['no-motion EPE (cm)']:.2f}x")
