"""Does spilling 23 MB views (written as `spill.ViewCache` writes them: fdatasync, then
POSIX_FADV_DONTNEED) at the loop's rate slow a compute loop on this machine, and does that grow as
tens of GB go to disk? Prints the compute block's median ms and the write's median ms per tenth.
usage: io_probe.py VIEWS WRITE(0|1) VIEWS_PER_SECOND   (files under $OSCD_SCRATCH or /tmp)"""
import os, sys, time, threading, json, tempfile
import numpy as np
import torch
torch.set_num_threads(1)
N = int(sys.argv[1]); write = sys.argv[2] == "1"; rate = float(sys.argv[3])
folder = tempfile.mkdtemp(prefix="ioprobe-", dir=os.environ.get("OSCD_SCRATCH", "/tmp"))
buf = np.random.default_rng(0).integers(0, 255, 23_100_000, dtype=np.uint8)
lat = []
stop = False
def writer():
    for k in range(N):
        t0 = time.perf_counter()
        p = f"{folder}/{k:07d}.bin"
        with open(p, "wb") as f:
            f.write(memoryview(buf)); f.flush(); os.fdatasync(f.fileno())
            os.posix_fadvise(f.fileno(), 0, 0, os.POSIX_FADV_DONTNEED)
        dt = time.perf_counter() - t0
        lat.append(dt)
        time.sleep(max(0.0, 1.0 / rate - dt))
        if stop: break
a = torch.randn(512, 512); b = torch.randn(512, 512)
def work():
    t0 = time.perf_counter()
    for _ in range(40): a @ b
    return time.perf_counter() - t0
th = threading.Thread(target=writer) if write else None
if th: th.start()
res = []
t_start = time.time()
dur = N / rate
while time.time() - t_start < dur:
    res.append((time.time() - t_start, work()))
    time.sleep(0.05)
stop = True
if th: th.join()
import shutil; shutil.rmtree(folder)
res = np.array(res)
nb = 10
edges = np.linspace(0, dur, nb + 1)
out = {"write": write, "blocks_ms": [], "write_lat_ms": []}
for i in range(nb):
    m = (res[:, 0] >= edges[i]) & (res[:, 0] < edges[i+1])
    out["blocks_ms"].append(round(float(np.median(res[m, 1])) * 1000, 2))
L = np.array(lat) * 1000
for i in range(nb):
    seg = L[i * len(L) // nb:(i + 1) * len(L) // nb]
    out["write_lat_ms"].append(round(float(np.median(seg)), 1) if len(seg) else None)
print(json.dumps(out))
