"""Training-log loss terms split by the view each step rendered (render_views=1: world_rng's draws replayed)."""
import sys
import numpy as np
sys.path.insert(0, "logs"); from parselog import parse
path, seed = sys.argv[1], int(sys.argv[2]); bounds = [int(x) for x in sys.argv[3].split(",")]
log = parse(path)
rng = np.random.default_rng([seed, 0, 1]); views = []
for _ in range(len(log)):
    views.append(int(rng.choice(2, 1, replace=False)[0])); rng.choice(4, 1, replace=False)
print("| steps | agentview cur_depth (m) | wrist cur_depth (m) | agentview cur_rgb | wrist cur_rgb | fut_flow | fut_stat | act |")
print("|---|---|---|---|---|---|---|---|")
for a, b in zip(bounds[:-1], bounds[1:]):
    w = [(r, v) for r, v in zip(log, views) if a < r["step"] <= b]
    m = lambda k, vv=None: np.mean([r[k] for r, v in w if vv is None or v == vv])
    print(f"| {a+1}-{b} | {m('cur_depth',0):.3f} | {m('cur_depth',1):.3f} | {m('cur_rgb',0):.3f} | {m('cur_rgb',1):.3f} | {m('fut_flow'):.3f} | {m('fut_stat'):.4f} | {m('act'):.3f} |")
