#!/usr/bin/env python3
"""Mutations of gac that the GAC reference's newer cases (iqn, top, reference_linear, empty,
uniform, cold) must catch: each is applied to the checkout at TREE, `cargo test --release -p gac-core --test
gac_reference` is run, and the file is restored. Run it in a worktree of its own (`git worktree
add /tmp/mut HEAD`), never in a checkout whose binaries trials pin:

    python benches/reference/mutate_gac_reference.py /tmp/mut [name ...]

Prints, per mutation, CAUGHT or NOT CAUGHT and the failing tests. The Boltzmann shift by 0 is
cancelled by the normalisation wherever exp does not overflow, so only `cold` (A / T in the
thousands) may catch it: the other cases passing it is the control.
"""
import subprocess
import sys

M=[
 ("state divisor = kept count","crates/gac-core/src/target.rs","WeightNormalization::State => n_states as f64,","WeightNormalization::State => row_state.len() as f64,"),
 ("state weights normalised over the batch","crates/gac-core/src/target.rs","WeightNormalization::State => (&|r| row_state[r], n_states),","WeightNormalization::State => (&|_| 0, 1),"),
 ("exp clip ignored","crates/gac-core/src/target.rs","TargetDistribution::ExpClipped { clip } => a.exp().min(clip),","TargetDistribution::ExpClipped { clip } => a.exp().min(clip.max(f64::INFINITY)),"),
 ("quirk collapse off","crates/gac-core/src/target.rs","reference_quirks && matches!(target,","false && reference_quirks && matches!(target,"),
 ("Boltzmann shift by 0 (cancels unless exp overflows)","crates/gac-core/src/target.rs","((a - max_adv[group(r)]) / temperature).exp()","(a / temperature).exp()"),
 ("uniform weights as linear","crates/gac-core/src/target.rs","TargetDistribution::Uniform => 1.0,","TargetDistribution::Uniform => a,"),
 ("Boltzmann temperature ignored","crates/gac-core/src/target.rs","((a - max_adv[group(r)]) / temperature).exp()","(a - max_adv[group(r)]).exp() + 0.0 * temperature"),
 ("keep top: one more","crates/gac-core/src/gac.rs","order[keep - 1].0 - f64::MIN_POSITIVE","order[keep.min(c - 1)].0 - f64::MIN_POSITIVE"),
 ("keep top: positive advantages only","crates/gac-core/src/gac.rs","order[keep - 1].0 - f64::MIN_POSITIVE","(order[keep - 1].0 - f64::MIN_POSITIVE).max(0.0)"),
 ("empty keep set: Adam steps anyway","crates/gac-core/src/gac.rs","            self.actor_opt.step(&mut self.actor);\n        }\n","            self.actor_opt.step(&mut self.actor);\n        } else {\n            self.actor.zero_grad();\n            self.actor_opt.step(&mut self.actor);\n        }\n"),
 ("IQN: tau embedding without leaky","crates/gac-core/src/actor/iqn.rs","        LEAKY.apply(t);\n",""),
 ("IQN: leaky backward of tau embedding dropped","crates/gac-core/src/actor/iqn.rs","        LEAKY.backward_in_place(&tr.t[..m * h], dt);\n",""),
 ("IQN: state gradient to the next row's state","crates/gac-core/src/actor/iqn.rs","scatter_add_rows(ds_rows, h, (0..m).map(|i| row_state[i % rows]), ds);","scatter_add_rows(ds_rows, h, (0..m).map(|i| row_state[(i + 1) % rows]), ds);"),
 ("IQN: training reads output 0","crates/gac-core/src/actor/iqn.rs","pred[r * dims + d] = tr.o[(d * rows + r) * dims + d];","pred[r * dims + d] = tr.o[(d * rows + r) * dims];"),
]
R = sys.argv[1].rstrip('/') + '/'
only = sys.argv[2:]
for name, f, old, new in M:
    if only and name not in only: continue
    src=open(R+f).read()
    assert src.count(old)==1, (name, src.count(old))
    open(R+f,'w').write(src.replace(old,new))
    try:
        p=subprocess.run(["nice","cargo","test","--release","-p","gac-core","--test","gac_reference"],cwd=R,capture_output=True,text=True)
        out=p.stdout+p.stderr
        failed=[l.split()[1] for l in out.splitlines() if l.startswith("test ") and l.endswith("FAILED")]
        if "error[" in out or "error:" in out and not failed:
            print(name, "BUILD/OTHER ERROR", [l for l in out.splitlines() if 'error' in l][:3], flush=True)
        else:
            print(f"{name}: {'CAUGHT' if failed else 'NOT CAUGHT'} by {failed}", flush=True)
    finally:
        open(R+f,'w').write(src)
