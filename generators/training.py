"""Training of TAE as in Algorithm 1 of the paper, deterministic for a seed and resumable.

Per mini-batch: (1) the adversarial generation loss of eq. (adv-loss), ``mean_i log(1 - D_i(G_i(x)))``, updates the
encoder G; (2) the discrimination loss of eq. (dis) updates the three discriminators against prior samples;
(3) the semi-supervised loss of eq. (semi-loss) on the labelled windows of the batch only (cross-entropy on
intention with inverse-square-root class weights, squared error on the standardized log headway) updates the
feature extractor and G; (4) the smooth-L1 prediction loss over all 30 steps updates F, G and the decoder R;
a share ``teacher_forcing`` of the labelled windows is decoded with the labels in place of the encoder's behavior
latents, so the decoder learns what each intention and headway look like. Two options (off by default) make it
execute an intention it is given (:mod:`generators.intention_forcing`): a share of the labelled windows decoded from
a history without lateral motion (``intention_cue_dropout``), and a weight on the lane-change windows' prediction loss.
In the diversity stage (``diversity_epochs`` epochs, the last ones unless ``polish_epochs`` follow it) the
diversity loss of eq. (diversity_loss) over the six behavior-conditioned decodings is added
to the prediction loss, and the mode classifier learns to pick the candidate closest to the ground truth. The
most-likely decoding is the prediction, so the diversity loss holds it fixed (``diversity_detach_anchor``) and
moves only the five edited behaviors, away from it and from each other; with ``diversity_remaining="prior"`` the
edited behaviors decode prior samples of the remaining latent, as generation does (:func:`generation_latents`).
Each phase has its own Adam optimizer with the paper's learning rates; over the last ``lr_decay_epochs`` epochs all
four decay to zero on a cosine schedule (per mini-batch), so the weights end at a low-noise point.

Steps (3) and (4) share one forward pass; their gradients are taken separately and applied by their own optimizers.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch
from torch import nn
from torch.nn import functional as fnn

from generators import __version__
from generators.epoch_selection import EpochSelector
from generators.errors import BadInput
from generators.intention_forcing import cue_free_decoding
from generators.intention_metrics import classification_report
from generators.latent_sets import (
    candidate_latents,
    decode_latent_sets,
    diversity_loss,
    flat_latents,
    generation_latents,
    sample_priors,
)
from generators.tae import N_INTENTIONS, TAE, TAEConfig
from generators.tae_features import MODEL_KEYS, leader_state, model_inputs
from generators.training_config import TrainConfig


def init_weights(model: nn.Module, generator: torch.Generator) -> None:
    """Re-initialize every parameter from ``generator`` (so weights depend on the seed alone)."""
    with torch.no_grad():
        for module in model.modules():
            if isinstance(module, nn.Linear | nn.Conv1d):
                nn.init.kaiming_uniform_(module.weight, a=math.sqrt(5), generator=generator)
                if module.bias is not None:
                    fan_in = module.weight[0].numel()
                    bound = 1.0 / math.sqrt(fan_in)
                    nn.init.uniform_(module.bias, -bound, bound, generator=generator)
        if isinstance(model, TAE):
            # the decoder starts as its physical base motion (car following / constant velocity): zero residual
            for last in [model.decoder[-1]] + ([model.refiner[-1]] if model.refiner is not None else []):
                nn.init.zeros_(last.weight)
                nn.init.zeros_(last.bias)


def _bce(logits: torch.Tensor, real: bool) -> torch.Tensor:
    target = torch.ones_like(logits) if real else torch.zeros_like(logits)
    return fnn.binary_cross_entropy_with_logits(logits, target)


class TAETrainer:
    """Holds the model, the four optimizers and the random generator; one call of :meth:`step` is one mini-batch."""

    def __init__(self, model: TAE, config: TrainConfig) -> None:
        self.model = model
        self.config = config
        self.generator = torch.Generator().manual_seed(config.seed)
        init_weights(model, self.generator)
        enc = [p for head in model.encoder_heads() for p in head.parameters()]
        feat = list(model.features.parameters())
        dec = [*model.decoder.parameters(), *(model.dec_context.parameters() if model.dec_context else [])]
        dec += list(model.refiner.parameters()) if model.refiner is not None else []
        disc = [p for d in model.discriminators() for p in d.parameters()]
        self.pred_params = feat + enc + dec + list(model.mode_classifier.parameters())
        self.semi_params = feat + enc
        self.opt_pred = torch.optim.Adam(self.pred_params, lr=config.lr_pred, foreach=True)
        self.opt_adv = torch.optim.Adam(enc, lr=config.lr_adv, foreach=True)
        self.opt_disc = torch.optim.Adam(disc, lr=config.lr_disc, foreach=True)
        self.opt_semi = torch.optim.Adam(self.semi_params, lr=config.lr_semi, foreach=True)
        freq = torch.tensor(model.cfg.intention_prior)
        # inverse-square-root class weights: rare lane changes are learned without drowning the keep class;
        # inverse weights: each class weighs as much as any other (balanced accuracy)
        power = 0.5 if config.intention_weights == "sqrt" else 1.0
        self.class_weights = (freq**-power) / (freq**-power * freq).sum()
        self.optimizers = {"pred": self.opt_pred, "adv": self.opt_adv, "disc": self.opt_disc, "semi": self.opt_semi}

    def _discriminate(self, z: dict[str, torch.Tensor]) -> list[torch.Tensor]:
        m = self.model
        if m.vanilla:
            return [m.disc_gauss(z["z_gauss"])]
        return [m.disc_int(z["z_int"]), m.disc_agg(z["u"]), m.disc_gauss(z["z_gauss"])]

    def _prior(self, n: int) -> dict[str, torch.Tensor]:
        m = self.model
        if m.vanilla:
            return {"z_gauss": torch.randn(n, m.cfg.latent_dim, generator=self.generator)}
        return sample_priors(m.cfg, n, self.generator)

    def step(self, batch: dict[str, torch.Tensor], diversity: bool = False) -> dict[str, float]:
        """One mini-batch of Algorithm 1; returns the losses."""
        m, cfg = self.model, self.config
        m.train()
        inputs = model_inputs(batch)
        fut = batch["target_fut"]
        n = fut.shape[0]
        # one pass of the feature extractor serves all phases: (1) and (2) do not update it, so they see its
        # output detached, and (3)-(4) backpropagate into it from the same graph
        lead = leader_state(inputs)
        x = m.features(inputs, lead)
        x_fixed = x.detach()
        # (1) adversarial generation loss -> G (features fixed)
        z = m.encode_features(x_fixed, lead)
        d_fake = self._discriminate(z)
        loss_adv = torch.stack([-fnn.softplus(d).mean() for d in d_fake]).mean()  # log(1 - sigmoid(d))
        self.opt_adv.zero_grad(set_to_none=True)
        loss_adv.backward()
        self.opt_adv.step()
        # (2) discrimination loss -> D_i
        prior = self._prior(n)
        with torch.no_grad():
            z = m.encode_features(x_fixed, lead)
        d_real = self._discriminate(prior)
        d_fake = self._discriminate(z)
        loss_disc = torch.stack([_bce(r, True) + _bce(f, False) for r, f in zip(d_real, d_fake, strict=True)]).mean()
        self.opt_disc.zero_grad(set_to_none=True)
        loss_disc.backward()
        self.opt_disc.step()
        # (3) semi-supervised loss on labelled windows and (4) prediction loss, one forward pass
        out = {**m.encode_features(x, lead), "x": x, "lead": lead}
        int_label = batch["intention_label"].long()
        has_int = (int_label >= 0) & (not m.vanilla)
        hw = batch["headway_label"]
        has_hw = torch.isfinite(hw) & (not m.vanilla)
        loss_semi = out["z_gauss"].sum() * 0.0
        u_all = (torch.log(torch.nan_to_num(hw, nan=1.0).clamp(min=1e-3)) - m.cfg.agg_mu) / m.cfg.agg_sigma
        if has_int.any():
            loss_semi = loss_semi + fnn.cross_entropy(
                out["int_logits"][has_int], int_label[has_int], weight=self.class_weights
            )
        if has_hw.any():
            loss_semi = loss_semi + fnn.mse_loss(out["u"][has_hw, 0], u_all[has_hw])
        # labelled windows decode with their labels (teacher forcing), so the decoder learns what each intention
        # and headway look like; unlabelled windows decode with the encoder's latents
        z_dec = out
        if not m.vanilla:
            if cfg.teacher_forcing >= 1.0:
                forced = torch.ones(n, dtype=torch.bool)
            else:
                forced = torch.rand(n, generator=self.generator) < cfg.teacher_forcing
            force_int, force_hw = has_int & forced, has_hw & forced
            z_dec = {
                "z_int": torch.where(
                    force_int.unsqueeze(-1), fnn.one_hot(int_label.clamp(min=0), N_INTENTIONS).float(), out["z_int"]
                ),
                "u": torch.where(force_hw.unsqueeze(-1), u_all.unsqueeze(-1), out["u"]),
                "z_gauss": out["z_gauss"],
            }
        traj = m.decode(z_dec, out["x"], out["lead"])
        if cfg.intention_cue_dropout > 0 and not m.vanilla:  # generators.intention_forcing
            rows = (has_int & (torch.rand(n, generator=self.generator) < cfg.intention_cue_dropout)).nonzero()[:, 0]
            if rows.numel():
                sub = {k: v[rows] for k, v in inputs.items()}
                cue_free = cue_free_decoding(m, sub, int_label[rows], u_all[rows], has_hw[rows])
                traj = traj.index_put((rows,), cue_free)
        if cfg.lane_change_pred_weight == 1.0:
            loss_pred = fnn.smooth_l1_loss(traj, fut)
        else:
            w = torch.where(int_label > 0, cfg.lane_change_pred_weight, 1.0)
            loss_pred = (fnn.smooth_l1_loss(traj, fut, reduction="none").mean((1, 2)) * w).sum() / w.sum()
        loss_div = torch.zeros(())
        loss_cls = torch.zeros(())
        if diversity:
            src = out
            if cfg.diversity_decoder_only:  # the encoding is a constant here: the loss moves only the decoder
                src = {**{k: v.detach() for k, v in out.items() if k != "lead"}, "lead": out["lead"]}
            lat_sets = candidate_latents(m, src, self.generator)
            cands = decode_latent_sets(m, src, lat_sets)
            if cfg.diversity_remaining == "prior" and not m.vanilla:
                # the most-likely set is the same as in cands: decode only the five edited ones
                edited = {k: v[:, 1:] for k, v in generation_latents(m, src, self.generator).items()}
                div_sets = torch.cat([cands[:, :1], decode_latent_sets(m, src, edited)], dim=1)
            else:
                div_sets = cands
            agents = None
            if cfg.diversity_agents == "leader":
                agents = out["lead"]["has"]  # [B] bool
            elif cfg.diversity_agents == "labelled":
                agents = torch.isfinite(hw)
            loss_div = diversity_loss(div_sets, cfg.diversity_sigma, cfg.diversity_detach_anchor, agents)
            scores = m.mode_scores(out["x"].detach(), cands.detach(), flat_latents(lat_sets).detach())
            best = (cands.detach() - fut.unsqueeze(1)).norm(dim=-1).mean(-1).argmin(-1)
            loss_cls = fnn.cross_entropy(scores, best)
        if m.vanilla:
            semi_grads = [None] * len(self.semi_params)
        else:
            semi_grads = torch.autograd.grad(loss_semi, self.semi_params, retain_graph=True, allow_unused=True)
        self.opt_pred.zero_grad(set_to_none=True)
        (loss_pred + cfg.diversity_weight * loss_div + loss_cls).backward()
        self.opt_pred.step()
        if not m.vanilla:
            self.opt_semi.zero_grad(set_to_none=True)
            for p, g in zip(self.semi_params, semi_grads, strict=True):
                p.grad = g
            self.opt_semi.step()
        losses = {
            "adv": loss_adv,
            "disc": loss_disc,
            "semi": loss_semi,
            "pred": loss_pred,
            "div": loss_div,
            "cls": loss_cls,
        }
        return {k: float(v.detach()) for k, v in losses.items()}

    # --- resumable state ------------------------------------------------------------------------------------
    def state_tensors(self) -> dict[str, torch.Tensor]:
        """Model weights, optimizer moments and the generator state as a flat dict of tensors (for safetensors)."""
        out = {f"model.{k}": v.detach().clone() for k, v in self.model.state_dict().items()}
        for name, opt in self.optimizers.items():
            for i, state in opt.state_dict()["state"].items():
                for key, value in state.items():
                    out[f"opt.{name}.{i}.{key}"] = torch.as_tensor(value).clone()
        out["generator"] = self.generator.get_state()
        return out

    def load_state_tensors(self, tensors: dict[str, torch.Tensor]) -> None:
        """Inverse of :meth:`state_tensors`."""
        self.model.load_state_dict({k[6:]: v for k, v in tensors.items() if k.startswith("model.")})
        for name, opt in self.optimizers.items():
            sd = opt.state_dict()
            state: dict[int, dict] = {}
            prefix = f"opt.{name}."
            for key, value in tensors.items():
                if key.startswith(prefix):
                    i, entry = key[len(prefix) :].split(".", 1)
                    state.setdefault(int(i), {})[entry] = value
            sd["state"] = state
            opt.load_state_dict(sd)
        self.generator.set_state(tensors["generator"])


def prior_from_labels(headway_labels: np.ndarray, intention_labels: np.ndarray) -> dict:
    """Log-normal (mu, sigma of ln s) of the labelled headways and the intention class frequencies."""
    h = headway_labels[np.isfinite(headway_labels) & (headway_labels > 0)].astype(np.float64)
    if h.size < 10:
        raise BadInput(f"need at least 10 headway labels to fit the aggressiveness prior, got {h.size}")
    logs = np.log(h)
    counts = np.array([(intention_labels == k).sum() for k in range(N_INTENTIONS)], dtype=np.float64) + 1.0
    return {
        "agg_mu": float(logs.mean()),
        "agg_sigma": float(logs.std()),
        "intention_prior": tuple(float(c) for c in counts / counts.sum()),
    }


def train_path_state(out: Path) -> Path:
    """Where the resumable training state of checkpoint ``out`` lives."""
    return out.with_name(out.name + ".train-state.safetensors")


def _to_tensors(arrays: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
    keys = (*MODEL_KEYS, "target_fut", "intention_label", "headway_label")
    keys += tuple(k for k in ("scene_id", "vehicle_id") if k in arrays)  # who drives each window
    return {k: torch.from_numpy(np.ascontiguousarray(arrays[k])) for k in keys}


@torch.no_grad()
def evaluate_losses(model: TAE, data: dict[str, torch.Tensor], batch_size: int = 512) -> dict[str, float | None]:
    """Most-likely ADE / FDE (m) over all windows; intention accuracy and balanced accuracy over the
    intention-labelled windows and headway MSE (s^2) over the headway-labelled ones of ``data``."""
    model.eval()
    n = data["target_fut"].shape[0]
    ade = fde = 0.0
    preds, labels = [], []
    se = 0.0
    n_hw = 0
    for s in range(0, n, batch_size):
        b = {k: v[s : s + batch_size] for k, v in data.items()}
        out = model(model_inputs(b), rollout="numba")
        err = (out["traj"] - b["target_fut"]).norm(dim=-1)
        ade += float(err.mean(-1).sum())
        fde += float(err[:, -1].sum())
        if model.vanilla:
            continue
        preds.append(out["int_logits"].argmax(-1).numpy())
        labels.append(b["intention_label"].numpy())
        hw = b["headway_label"]
        ok = torch.isfinite(hw)
        se += float(((out["tau"][ok, 0] - hw[ok]) ** 2).sum())
        n_hw += int(ok.sum())
    report = classification_report(np.concatenate(preds), np.concatenate(labels)) if preds else {}
    return {
        "ade_m": ade / n,
        "fde_m": fde / n,
        "intention_accuracy": report.get("accuracy") or 0.0,
        "intention_balanced_accuracy": report.get("balanced_accuracy"),
        "headway_mse_s2": se / max(n_hw, 1),
    }


def train_generator(
    data_dir: str | Path,
    out: str | Path,
    train_config: TrainConfig,
    model_overrides: dict | None = None,
    resume: bool = False,
    progress: bool = True,
    max_train_windows: int | None = None,
) -> dict:
    """Train TAE on a dataset directory and write the checkpoint ``out``; returns its metadata.

    After every epoch the full training state (weights, optimizer moments, random state, loss log) is written
    atomically next to ``out``; ``resume=True`` continues from it and gives the same weights as an uninterrupted run.

    Args:
        data_dir: dataset made by ``tae-stress data synth`` / ``data import``.
        out: checkpoint path (``.safetensors``).
        train_config: optimization settings.
        model_overrides: TAEConfig fields to change (the prior is always fitted on the training labels).
        resume: continue an interrupted run of the same settings.
        progress: show a progress bar.
        max_train_windows: use only the first N training windows (for quick runs).
    """
    from safetensors.torch import load_file, save_file
    from tqdm import tqdm

    from generators import dataset as ds
    from generators.atomic_io import atomic_path
    from generators.checkpoint import save_checkpoint

    out = Path(out)
    data_dir = Path(data_dir)
    manifest_hash = ds.file_sha256(data_dir / ds.MANIFEST_NAME) if (data_dir / ds.MANIFEST_NAME).is_file() else None
    train_np = ds.load_split(data_dir, "train")
    if max_train_windows:
        train_np = {k: v[:max_train_windows] for k, v in train_np.items()}
    try:
        val = _to_tensors(ds.load_split(data_dir, "val"))
    except ValueError:
        val = None
    selector = EpochSelector(train_config.select)
    if selector.active and val is None:
        raise BadInput(
            f"--select {train_config.select} chooses the epoch on the val split, but {data_dir} has none; make the "
            "dataset with more scenes (val gets one from 3 scenes) or pass --select last"
        )
    prior = prior_from_labels(train_np["headway_label"], train_np["intention_label"])
    cfg = TAEConfig.from_dict({**(model_overrides or {}), **prior})
    train = _to_tensors(train_np)
    model = TAE(cfg)
    trainer = TAETrainer(model, train_config)
    state_path = train_path_state(out)
    run_id = {
        "train_config": asdict(train_config),
        "model_config": cfg.to_dict(),
        "dataset_manifest_sha256": manifest_hash,
        "max_train_windows": max_train_windows,
    }
    log: list[dict] = []
    start_epoch = 0
    if resume and state_path.is_file():
        from safetensors import safe_open

        with safe_open(str(state_path), framework="pt") as fh:
            meta = json.loads(fh.metadata()["state"])
        if meta["run"] != run_id:
            raise BadInput(
                f"--resume: {state_path} was made with other settings or data; rerun with the original "
                "settings or delete it"
            )
        tensors = load_file(str(state_path))
        trainer.load_state_tensors(tensors)
        selector.load(meta.get("best", {}), tensors)
        log = meta["log"]
        start_epoch = meta["epoch"] + 1
    elif not resume and state_path.exists():
        raise BadInput(f"{state_path} exists from an earlier run; pass --resume to continue it or delete it")
    n = train["target_fut"].shape[0]
    bs = train_config.batch_size
    steps = n // bs
    if steps < 1:
        raise BadInput(f"the training split has {n} windows, fewer than one batch of {bs}")
    for epoch in range(start_epoch, train_config.epochs):
        diversity = train_config.in_diversity_stage(epoch)
        order = torch.randperm(n, generator=trainer.generator)
        sums: dict[str, float] = {}
        bar = tqdm(range(steps), desc=f"epoch {epoch + 1}/{train_config.epochs}", disable=not progress, leave=False)
        for i in bar:
            factor = train_config.lr_factor(epoch, i, steps)
            for name, opt in trainer.optimizers.items():
                for group in opt.param_groups:
                    group["lr"] = getattr(train_config, f"lr_{name}") * factor
            idx = order[i * bs : (i + 1) * bs]
            losses = trainer.step({k: v[idx] for k, v in train.items()}, diversity=diversity)
            for k, v in losses.items():
                sums[k] = sums.get(k, 0.0) + v
            if i % 20 == 0:
                bar.set_postfix(pred=f"{losses['pred']:.3f}", semi=f"{losses['semi']:.3f}")
        entry = {"epoch": epoch + 1, "diversity_stage": diversity, **{k: v / steps for k, v in sums.items()}}
        if val is not None:
            entry["val"] = evaluate_losses(model, val)
            selector.update(epoch + 1, entry["val"], model)
        log.append(entry)
        if progress:
            vtxt = ""
            if val is not None:
                bal = entry["val"]["intention_balanced_accuracy"]
                vtxt = f" val ADE {entry['val']['ade_m']:.2f} m" + (f" bal.acc {bal:.3f}" if bal is not None else "")
            print(
                f"epoch {epoch + 1}: pred {entry['pred']:.4f} semi {entry['semi']:.4f} adv {entry['adv']:.4f} "
                f"disc {entry['disc']:.4f}{vtxt}",
                flush=True,
            )
        with atomic_path(state_path) as tmp:
            state = {"run": run_id, "epoch": epoch, "log": log}
            best, best_tensors = selector.state()
            if selector.active:
                state["best"] = best
            save_file({**trainer.state_tensors(), **best_tensors}, tmp, metadata={"state": json.dumps(state)})
    chosen = selector.apply(model, len(log))
    if train_config.lane_change_decision:  # generators.lane_change_decision, on the kept weights' encoder
        from generators.lane_change_decision import fit_for_model

        decision = fit_for_model(model, train).to_dict()
    metadata = {
        "dataset_manifest_sha256": manifest_hash,
        "dataset": str(data_dir),
        "prior": {"agg_mu": cfg.agg_mu, "agg_sigma": cfg.agg_sigma, "intention_prior": list(cfg.intention_prior)},
        "train_config": asdict(train_config),
        "metrics": log[chosen["epoch"] - 1].get("val", {}) if log else {},
        "selection": chosen,
        "log": log,
        "package_version": __version__,
    }
    if train_config.lane_change_decision:
        metadata["lane_change_decision"] = decision
    save_checkpoint(model, out, metadata)
    return metadata
