"""A model of the pipelined online loop on two cores: per-frame stage times (localise, render,
cues, commit) drawn ±30 % around a profile, 300 frames, FPS over frames 50–300.
- fixed: the layout before session 31, a worker localising and rendering, the calling thread
  computing the cues and committing, one frame handed over (queue depth 1);
- shared: session 31's `pipelined`, every thread running the oldest frame's next stage, the calling
  thread committing in order, frames read instantly, at most `in_flight` of them beside the one being
  committed (`loop.in_flight`).
usage: loop_model.py [OUT.json]"""
import heapq
import json
import random
import sys

PROFILES = {"session 22's machine (ms)": (77, 122, 128, 93), "session 31, dev s11": (33, 87, 57, 70),
            "render-bound": (60, 150, 40, 60)}


def draws(st, n, jit, seed):
    rnd = random.Random(seed)
    return [[s * (1 + jit * (2 * rnd.random() - 1)) for s in st] for _ in range(n)]


def fixed(st, n=300, jit=0.3, seed=0):
    T = draws(st, n, jit, seed)
    tw, tc, done, started = 0.0, 0.0, [0.0] * n, [0.0] * n
    for k in range(n):
        if k >= 2:                       # the worker holds frame k until the caller took frame k-1 (depth 1)
            tw = max(tw, started[k - 2])
        tw += T[k][0] + T[k][1]
        started[k] = max(tc, tw)
        tc = started[k] + T[k][2] + T[k][3]
        done[k] = tc
    return (n - 51) / (done[-1] - done[50]) * 1000


def shared(st, n=300, jit=0.3, seed=0, in_flight=3):
    """FPS of the shared scheduler; `in_flight`: frames read beside the one being committed."""
    T = draws(st, n, jit, seed)
    m = len(st) - 1
    nxt, busy, read, committed, done = [0] * n, [False] * n, 0, 0, []
    ev, running = [(0.0, "worker"), (0.0, "caller")], {}
    while committed < n:
        t, who = heapq.heappop(ev)
        if who in running:
            k, s = running.pop(who)
            busy[k] = False
            if s == m:
                committed += 1
                done.append(t)
            else:
                nxt[k] += 1
        task = None
        if who == "caller" and committed < read and nxt[committed] == m and not busy[committed]:
            task = (committed, m)
        for k in range(committed, read):
            if task is None and nxt[k] < m and not busy[k]:
                task = (k, nxt[k])
        if task is None and read < n and read - committed < in_flight + 1:
            read += 1
            task = (read - 1, 0)
        if task is None:
            heapq.heappush(ev, (t + 0.5, who))
            continue
        busy[task[0]] = True
        running[who] = task
        heapq.heappush(ev, (t + T[task[0]][task[1]], who))
    return (n - 51) / (done[-1] - done[50]) * 1000


rows = {}
for name, st in PROFILES.items():
    rows[name] = {"stages_ms": st, "fixed": fixed(st), **{f"shared_in_flight_{k}": shared(st, in_flight=k) for k in (3, 2, 1)},
                  "bound_2_cores": 2000 / sum(st)}
print("| profile (localise, render, cues, commit ms) | fixed layout | shared, in flight 3 / 2 / 1 | bound |")
print("|---|---|---|---|")
for name, r in rows.items():
    print(f"| {name} {r['stages_ms']} | {r['fixed']:.2f} | {r['shared_in_flight_3']:.2f} / "
          f"{r['shared_in_flight_2']:.2f} / {r['shared_in_flight_1']:.2f} | {r['bound_2_cores']:.2f} |")
if len(sys.argv) > 1:
    open(sys.argv[1], "w").write(json.dumps(rows, indent=1))
