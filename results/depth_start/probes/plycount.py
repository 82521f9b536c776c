"""Probe: splats per field below the table top (z < -1 cm), and splats moving > 1 cm between two .ply files."""
import sys, numpy as np
sys.path.insert(0, '/tmp/plyf')
from plyfile import PlyData
a, b = (PlyData.read(f)['vertex'] for f in sys.argv[1:3])
pa = np.stack([a['x'], a['y'], a['z']], 1); pb = np.stack([b['x'], b['y'], b['z']], 1)
n = len(pa) // 2
print(len(pa), "splats; below the table: agentview field", int((pa[:n, 2] < -0.01).sum()), "wrist field", int((pa[n:, 2] < -0.01).sum()))
print("moving > 1 cm:", int((np.linalg.norm(pb - pa, axis=1) > 0.01).sum()))
