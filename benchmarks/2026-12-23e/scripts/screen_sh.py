"""Screen: view-dependent change values (a degree-1 SH lobe per Gaussian) against the constant one,
by a patched fusion step (before the project had `fusion.value_sh_degree`).
c_v(g) = clamp(0.5 + 0.282·d0 + Y1·(dir_v(g)·d1) [· k], 0, 1), dir_v(g) the unit vector from the Gaussian to
view v's camera centre. GT poses, cpu preset, sequential (`screen.py`). Usage: screen_sh.py OUT.json SCENE...;
env VARIANTS (e.g. base,sh1), SHSCALE, SHDECAY, TAG (appended to the sh1 rows' key)."""
import contextlib, math, os, sys
from pathlib import Path
import torch
torch.set_num_threads(1)
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from screen import screen                 # noqa: E402

#: these screens ran before the direction lobe was the `cpu` preset's default
BEFORE_LOBE = {"fusion.value_sh_degree": 0}
from oscd_core.change import fusion as F
from oscd_core.change import representation as R
from oscd_core.change.representation import value_floor, value_ceiling

Y1 = 0.4886025119029199 * float(os.environ.get("SHSCALE", "1"))
DECAY = float(os.environ.get("SHDECAY", "0"))
orig_step, orig_map = F.fusion_step, R.ChangeState.change_map

def dirs_of(state, v):
    key = "_dirs"
    if v.__dict__.get(key) is None:
        c = torch.as_tensor(v.camera.center, dtype=torch.float32)
        d = c[None] - state.geometry.means.float()
        v.__dict__[key] = d / d.norm(dim=1, keepdim=True).clamp_min(1e-9)
    return v.__dict__[key]

def ensure(state):
    if state.d.dim() == 1:
        n = state.d.numel()
        state.d = torch.cat([state.d[:, None], torch.zeros(n, 3)], 1)
        state.exp_avg = torch.cat([state.exp_avg[:, None], torch.zeros(n, 3)], 1)
        state.exp_avg_sq = torch.cat([state.exp_avg_sq[:, None], torch.zeros(n, 3)], 1)

def x_of(state, v):
    cfg = state.config
    return cfg.value_offset + cfg.value_scale * state.d[:, 0] + Y1 * (dirs_of(state, v) * state.d[:, 1:]).sum(1)

def step_sh(state, i, path=None, backend="torch"):
    ensure(state)
    cfg = state.config
    v = state.views[i]
    x = x_of(state, v)
    c = x.clamp(0.0, cfg.max_value or 1e9)
    W, WT = v.matrices()
    m = torch.mv(W, c)
    M = torch.sigmoid(m.clamp(0.0, 1.0))
    C = v.cue; P = m.numel()
    mean_m = M.mean()
    g_M = -C + 2.0 * mean_m / (1.0 + mean_m * mean_m)
    inside = (m >= 0.0) & (m <= 1.0)
    g_m = g_M * (M * (1.0 - M)) * inside / P
    g_c = torch.mv(WT, g_m) * ((x >= 0.0) & (x <= (cfg.max_value or 1e9)))
    g = torch.cat([(g_c * cfg.value_scale)[:, None], (g_c * Y1)[:, None] * dirs_of(state, v)], 1)
    if DECAY > 0:
        g[:, 1:] += DECAY * state.d[:, 1:] * (g_c != 0)[:, None]
    state.step += 1
    b1, b2 = cfg.beta1, cfg.beta2
    state.exp_avg.mul_(b1).add_(g, alpha=1 - b1)
    state.exp_avg_sq.mul_(b2).addcmul_(g, g, value=1 - b2)
    bc1 = 1 - b1 ** state.step; bc2 = 1 - b2 ** state.step
    denom = (state.exp_avg_sq.sqrt() / math.sqrt(bc2)).add_(cfg.adam_eps)
    state.d.addcdiv_(state.exp_avg, denom, value=-cfg.lr / bc1)
    state.d[:, 0].clamp_(min=value_floor(cfg), max=value_ceiling(cfg))
    return 0.0

def map_sh(self, i):
    if self.d.dim() == 1:
        return orig_map(self, i)
    v = self.views[i]
    c = x_of(self, v).clamp(0.0, 1.0)
    return torch.mv(v.matrices()[0], c).clamp(0, 1).reshape(v.height, v.width)


@contextlib.contextmanager
def lobe():
    F.fusion_step, R.ChangeState.change_map = step_sh, map_sh
    try:
        yield
    finally:
        F.fusion_step, R.ChangeState.change_map = orig_step, orig_map


tag = os.environ.get("TAG", "")
wanted = os.environ.get("VARIANTS", "base,sh1").split(",")
variants = {"base": contextlib.nullcontext, "sh1": lobe}
screen(Path(sys.argv[1]), sys.argv[2:], {k + (tag if k != "base" else ""): variants[k] for k in wanted},
       overrides=BEFORE_LOBE)
