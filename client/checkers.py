"""Loading the edge's checker — a verifier variant or the replan gate — for `svvla-edge` and `svvla eval` alike.

A folder holds one or the other (`gate.json` or `verifier.json`); without a folder the shipped one
of the kind asked for is used, and without that an untrained verifier, said out loud, so that a
smoke run works before anything is trained (a gate cannot be untrained: it needs its calibration).
"""

from __future__ import annotations

from pathlib import Path

from svvla.checkpoints import default_verifier_checkpoint
from svvla.client.gate import TorchGate
from svvla.client.verifier import VARIANTS, TorchVerifier, Verifier, VerifierConfig, variant_flags


def load_checker(
    path: Path | None, context_dim: int, variant: str | None = None, check_context: bool = True
) -> tuple[Verifier | TorchGate, str]:
    """The checker and a line saying what it is. `variant` None: what `path` holds, else the shipped
    gate, else the shipped verifier; a variant name ("gate", "full", "no-context", ...): that one. An
    untrained one is built for F0 of `context_dim`; a trained one is refused for another size unless
    `check_context` is False (the caller checks it later)."""
    if variant is None:
        path = path or default_verifier_checkpoint("gate") or default_verifier_checkpoint("full")
        variant = "gate" if path is not None and TorchGate.is_gate_folder(path) else "full"
        if path is not None and variant == "full":
            variant = _variant_of(TorchVerifier.load(path))
    if variant == "gate":
        path = path or default_verifier_checkpoint("gate")
        if path is None or not TorchGate.is_gate_folder(path):
            raise ValueError(f"a replan gate is needed (svvla train gate); {path or 'none is shipped'} holds none")
        gate = TorchGate.load(path)
        if check_context:
            gate.check_context(context_dim)
        return gate, f"replan gate {path}"
    if variant not in VARIANTS:
        raise ValueError(f"unknown verifier variant {variant!r}; known: gate, {', '.join(VARIANTS)}")
    path = path or default_verifier_checkpoint(variant)
    if context_dim == 0 and VARIANTS[variant][1]:
        raise ValueError(
            f"the planner has no F0 (context_dim 0) and the {variant} verifier reads one: use a no-context verifier "
            "or a replan gate"
        )
    if path is None:
        use_image, use_context, use_plan = VARIANTS[variant]
        config = VerifierConfig(
            context_dim=context_dim, use_image=use_image, use_context=use_context, use_plan=use_plan
        )
        return TorchVerifier.fresh(config), f"UNTRAINED {variant} verifier (no checkpoint given or shipped)"
    verifier = TorchVerifier.load(path)
    if check_context:
        verifier.check_context(context_dim)
    if variant_flags(verifier.cfg) != VARIANTS[variant]:
        raise ValueError(f"{path} is not a {variant} verifier")
    return verifier, f"{variant} verifier, trained checkpoint {path}"


def _variant_of(verifier: TorchVerifier) -> str:
    flags = variant_flags(verifier.cfg)
    return next(name for name, want in VARIANTS.items() if want == flags)
