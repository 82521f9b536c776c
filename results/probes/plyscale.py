"""Probe (lives only in the commit that ran it): median splat scale (cm) and opacity of each view's field in world_current.ply. usage: plyscale.py <dir>..."""
import sys, numpy as np
for d in sys.argv[1:]:
    raw = open(d + "/world_current.ply", "rb").read(); v = np.frombuffer(raw[raw.index(b"end_header\n") + 11:], np.float32).reshape(-1, 17)
    n = len(v) // 2; sc = np.exp(v[:, 10:13]).max(1) * 100; op = 1 / (1 + np.exp(-v[:, 9]))
    print(d, "agentview: scale %.2f cm, opacity %.2f | wrist: scale %.2f cm, opacity %.2f" % (np.median(sc[:n]), np.median(op[:n]), np.median(sc[n:]), np.median(op[n:])))
