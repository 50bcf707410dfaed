import os, time, sys, numpy as np
mode = sys.argv[1]
a = np.random.rand(23_600_000 // 8)
ts = []; cpu = []
for i in range(int(sys.argv[2])):
    t = time.perf_counter(); c = time.process_time()
    p = f"/tmp/wt/{i}.bin"
    with open(p + ".tmp", "wb") as f:
        f.write(memoryview(a).cast("B"))
        if mode == "sync":
            f.flush(); os.fdatasync(f.fileno()); os.posix_fadvise(f.fileno(), 0, 0, os.POSIX_FADV_DONTNEED)
    os.replace(p + ".tmp", p)
    ts.append(time.perf_counter() - t); cpu.append(time.process_time() - c)
ts = np.array(ts) * 1e3
for s in range(0, len(ts), 100):
    print(mode, s, "median ms %.1f  max %.1f  cpu %.1f" % (np.median(ts[s:s+100]), ts[s:s+100].max(), np.median(cpu[s:s+100]) * 1e3))
