"""Screen: Adam's bias correction per Gaussian (each Gaussian's optimiser starts at its first
nonzero gradient) and lazy Adam, vs the global one. GT poses, cpu preset, sequential loop (`screen.py`).
Usage: screen_adam.py OUT.json SCENE...; env VARIANTS (global,local,lazy)."""
import contextlib, os, sys
from pathlib import Path
import torch
torch.set_num_threads(1)
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from screen import screen                 # noqa: E402

#: these screens ran before the direction lobe was the `cpu` preset's default
BEFORE_LOBE = {"fusion.value_sh_degree": 0}
from oscd_core.change import fusion as F
from oscd_core.change.representation import value_floor, value_ceiling

orig = F.adam_update

def adam_local(state, grad):
    """Per-element bias correction from each element's first nonzero gradient (moments as torch's)."""
    cfg = state.config
    state.step += 1
    t0 = getattr(state, "_t0", None)
    if t0 is None or t0.numel() != grad.numel():
        t0 = torch.full((grad.numel(),), -1, dtype=torch.int64)
        state._t0 = t0
    new = (t0 < 0) & (grad != 0)
    t0[new] = state.step
    n = (state.step - t0 + 1).clamp_min(1).double()
    b1, b2 = cfg.beta1, cfg.beta2
    state.exp_avg.mul_(b1).add_(grad, alpha=1 - b1)
    state.exp_avg_sq.mul_(b2).addcmul_(grad, grad, value=1 - b2)
    bc1 = (1 - b1 ** n).float()
    bc2 = (1 - b2 ** n).float()
    denom = (state.exp_avg_sq.sqrt() / bc2.sqrt()).add_(cfg.adam_eps)
    state.d.addcdiv_(state.exp_avg / bc1, denom, value=-cfg.lr)
    if cfg.project_values:
        state.d.clamp_(min=value_floor(cfg))
    if cfg.max_value is not None:
        state.d.clamp_(max=value_ceiling(cfg))

def adam_lazy(state, grad):
    """Lazy Adam: moments and step only where the gradient is nonzero, per-element counts."""
    cfg = state.config
    state.step += 1
    cnt = getattr(state, "_cnt", None)
    if cnt is None or cnt.numel() != grad.numel():
        cnt = torch.zeros(grad.numel(), dtype=torch.int64); state._cnt = cnt
    nz = grad != 0
    cnt += nz
    b1, b2 = cfg.beta1, cfg.beta2
    g = grad[nz]
    m = state.exp_avg[nz] * b1 + (1 - b1) * g
    v = state.exp_avg_sq[nz] * b2 + (1 - b2) * g * g
    state.exp_avg[nz] = m; state.exp_avg_sq[nz] = v
    n = cnt[nz].double()
    bc1 = (1 - b1 ** n).float(); bc2 = (1 - b2 ** n).float()
    state.d[nz] -= cfg.lr * (m / bc1) / ((v / bc2).sqrt() + cfg.adam_eps)
    if cfg.project_values:
        state.d.clamp_(min=value_floor(cfg))
    if cfg.max_value is not None:
        state.d.clamp_(max=value_ceiling(cfg))

VARIANTS = {"global": orig, "local": adam_local, "lazy": adam_lazy}


def patched(fn):
    @contextlib.contextmanager
    def ctx():
        F.adam_update = fn
        try:
            yield
        finally:
            F.adam_update = orig
    return ctx


names = os.environ.get("VARIANTS", "global,local").split(",")
screen(Path(sys.argv[1]), sys.argv[2:], {v: patched(VARIANTS[v]) for v in names}, overrides=BEFORE_LOBE)
