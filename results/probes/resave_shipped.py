"""Probe (lives only in the commit that ran it): re-save the shipped base and seed-0 policies without the removed probe switches."""
import hashlib, re, torch, sys
sys.path.insert(0, ".")
import train
REMOVED = {"camera_frame_rays": False, "world_reads_sg": False, "fine_image_features": True,
           "detach_image_features": True}
def resave(path, **train_config):
    c = torch.load(path, weights_only=True)
    for k, v in REMOVED.items():
        assert c["model_config"].pop(k) == v, (path, k)
    c["train_config"].update(train_config)
    fmt = c.pop("format")
    train.save_checkpoint(path, **c)
    return hashlib.sha256(open(path, "rb").read()).hexdigest()
old = train.BASE_SHA256
sha = resave("results/base/base.pt")
for v in ("pi05", "full"):
    p = f"results/main/{v}_s0/policy.pt"
    assert torch.load(p, weights_only=True)["train_config"]["base_sha256"] == old
    resave(p, base_sha256=sha)
src = open("train.py").read().replace(old, sha)
open("train.py", "w").write(src)
print("base SHA-256", old, "->", sha)
