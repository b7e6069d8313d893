"""Settings of TAE's training (:func:`generators.training.train_generator`), checked on construction."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from generators.epoch_selection import SELECTIONS
from generators.errors import BadInput

DIVERSITY_REMAINING = ("encoded", "prior")
DIVERSITY_AGENTS = ("all", "leader", "labelled")
INTENTION_WEIGHTS = ("sqrt", "inverse")


@dataclass(frozen=True)
class TrainConfig:
    """Optimization settings (the paper's defaults).

    Attributes:
        epochs: passes over the training split.
        batch_size: windows per mini-batch.
        lr_pred, lr_adv, lr_disc, lr_semi: Adam learning rates of the four phases.
        diversity_epochs: epochs that add the diversity loss and train the mode classifier (the last ones, before
            any ``polish_epochs``).
        polish_epochs: final epochs after the diversity stage with the diversity loss off again (0 = none).
        diversity_weight: weight of the diversity loss; diversity_sigma: sigma_d of eq. (diversity_loss) (m^2).
        diversity_detach_anchor: hold the most-likely decoding fixed in the diversity loss (gradients flow into the
            five edited behaviors only).
        diversity_remaining: remaining latent of the five edited behaviors in the diversity stage: "encoded" (the
            prediction modes) or "prior" (standard-Gaussian samples, as :func:`generation_latents`).
        diversity_agents: windows whose six behaviors the diversity loss spreads: "all", "leader" (those with a
            leader, where a headway edit can act) or "labelled" (those with a headway label: steady following).
        diversity_decoder_only: the diversity loss moves the decoder only (the encoder's latents and context
            feature enter it as constants); else it also moves the feature extractor and the encoder.
        lr_decay_epochs: final epochs over which every learning rate decays to zero (cosine, per mini-batch);
            0 keeps them constant.
        teacher_forcing: share of labelled windows decoded with their labels instead of the encoder's behavior
            latents (the rest teach the decoder to predict from what the encoder infers).
        intention_cue_dropout: share of the intention-labelled windows (every class alike) decoded from their
            history without its lateral motion and with their intention label
            (:func:`generators.intention_forcing.cue_free_decoding`), so a lane change must be read from z_int
            rather than from the approach drift; 0 (default) = off.
        lane_change_pred_weight: weight of the left / right labelled windows in the prediction loss (the others
            weigh 1); 1 (default) = the plain mean.
        intention_weights: class weights of the intention cross-entropy, from the prior's class frequencies f:
            "sqrt" (f^-1/2, normalized) or "inverse" (f^-1: balanced).
        seed: seed of initialization, shuffling and prior sampling.
        select: which epoch's weights the checkpoint keeps: "last", or the epoch with the best validation figure
            (``SELECTIONS``: lowest val ADE / FDE, highest val intention balanced accuracy; the first such epoch on
            ties). Selection needs a val split; the test split plays no part.
    """

    epochs: int = field(default=30, metadata={"help": "epochs (default 30, as the paper)"})
    batch_size: int = field(default=32, metadata={"help": "mini-batch size (default 32, as the paper)"})
    lr_pred: float = 1e-4
    lr_adv: float = 1e-5
    lr_disc: float = 1e-5
    lr_semi: float = field(
        default=5e-5,
        metadata={
            "metavar": "LR",
            "help": "learning rate of the semi-supervised phase (intention and headway labels; default 5e-5)",
        },
    )
    diversity_epochs: int = field(default=5, metadata={"help": "final epochs with the diversity loss (default 5)"})
    polish_epochs: int = field(
        default=0,
        metadata={"help": "final epochs after the diversity stage with the diversity loss off again (default 0)"},
    )
    diversity_weight: float = field(default=1.0, metadata={"help": "weight of the diversity loss (default 1)"})
    diversity_sigma: float = 100.0
    diversity_detach_anchor: bool = True
    diversity_remaining: str = field(
        default="encoded",
        metadata={
            "choices": DIVERSITY_REMAINING,
            "help": "remaining latent of the five edited behaviors in the diversity loss: the encoded one (prediction "
            "modes) or prior samples (as generation draws them); default encoded",
        },
    )
    diversity_agents: str = field(
        default="all",
        metadata={
            "choices": DIVERSITY_AGENTS,
            "help": "windows whose six behaviors the diversity loss spreads: all, those with a leader (where a headway "
            "edit can act) or those with a headway label (steady following); default all",
        },
    )
    diversity_decoder_only: bool = field(
        default=False,
        metadata={
            "help": "the diversity loss moves only the decoder, not the feature extractor and encoder (default: all)"
        },
    )
    lr_decay_epochs: int = field(
        default=0,
        metadata={"help": "final epochs over which all learning rates decay to zero on a cosine (default 0: constant)"},
    )
    teacher_forcing: float = field(
        default=1.0,
        metadata={
            "help": "share of labelled windows decoded with their labels instead of the encoder's behavior latents "
            "(default 1; the rest teach the decoder to predict from what the encoder infers)"
        },
    )
    intention_cue_dropout: float = field(
        default=0.0,
        metadata={
            "help": "share of the intention-labelled windows also decoded from a history without lateral motion, with "
            "their label, so that a lane change is read from the intention latent (default 0)"
        },
    )
    lane_change_pred_weight: float = field(
        default=1.0,
        metadata={"help": "weight of the left / right labelled windows in the prediction loss (default 1)"},
    )
    intention_weights: str = field(
        default="sqrt",
        metadata={
            "choices": INTENTION_WEIGHTS,
            "help": "class weights of the intention loss: inverse square root of the class frequencies (sqrt, "
            "default) or their inverse (inverse: every class counts as much, for balanced accuracy)",
        },
    )
    seed: int = field(default=0, metadata={"help": "seed of initialization, shuffling and prior samples"})
    lane_change_decision: bool = field(
        default=False,
        metadata={"help": "also fit the score-conditioned lane-change decision on the training windows (default off)"},
    )
    select: str = field(
        default="last",
        metadata={
            "choices": tuple(SELECTIONS),
            "help": "weights the checkpoint keeps: the last epoch's (default), or the epoch with the lowest "
            "validation ADE (val-ade) / FDE (val-fde) or the highest validation intention balanced accuracy "
            "(val-intention); needs a val split",
        },
    )

    def __post_init__(self) -> None:
        if not isinstance(self.epochs, int) or self.epochs < 1:
            raise BadInput(f"epochs must be an integer >= 1, got {self.epochs!r}")
        if not isinstance(self.batch_size, int) or self.batch_size < 2:
            raise BadInput(f"batch_size must be an integer >= 2, got {self.batch_size!r}")
        for name in ("lr_pred", "lr_adv", "lr_disc", "lr_semi", "diversity_sigma"):
            if not getattr(self, name) > 0:
                raise BadInput(f"{name} must be > 0, got {getattr(self, name)!r}")
        if not self.diversity_weight >= 0:
            raise BadInput(f"diversity_weight must be >= 0, got {self.diversity_weight!r}")
        if not 0.0 <= self.teacher_forcing <= 1.0:
            raise BadInput(f"teacher_forcing must be within [0, 1], got {self.teacher_forcing!r}")
        if not 0.0 <= self.intention_cue_dropout <= 1.0:
            raise BadInput(f"intention_cue_dropout must be within [0, 1], got {self.intention_cue_dropout!r}")
        if not self.lane_change_pred_weight > 0:
            raise BadInput(f"lane_change_pred_weight must be > 0, got {self.lane_change_pred_weight!r}")
        if not 0 <= self.diversity_epochs <= self.epochs:
            raise BadInput(f"diversity_epochs must be within [0, epochs={self.epochs}], got {self.diversity_epochs}")
        if not (isinstance(self.polish_epochs, int) and 0 <= self.polish_epochs <= self.epochs - self.diversity_epochs):
            raise BadInput(
                f"polish_epochs must be within [0, epochs - diversity_epochs = {self.epochs - self.diversity_epochs}]"
                f", got {self.polish_epochs!r}"
            )
        if not (isinstance(self.lr_decay_epochs, int) and 0 <= self.lr_decay_epochs <= self.epochs):
            raise BadInput(f"lr_decay_epochs must be within [0, epochs={self.epochs}], got {self.lr_decay_epochs!r}")
        if self.diversity_agents not in DIVERSITY_AGENTS:
            raise BadInput(f"diversity_agents must be one of {DIVERSITY_AGENTS}, got {self.diversity_agents!r}")
        if self.intention_weights not in INTENTION_WEIGHTS:
            raise BadInput(f"intention_weights must be one of {INTENTION_WEIGHTS}, got {self.intention_weights!r}")
        if self.select not in SELECTIONS:
            raise BadInput(f"select must be one of {tuple(SELECTIONS)}, got {self.select!r}")
        if self.diversity_remaining not in DIVERSITY_REMAINING:
            raise BadInput(
                f"diversity_remaining must be one of {DIVERSITY_REMAINING}, got {self.diversity_remaining!r}"
            )

    def in_diversity_stage(self, epoch: int) -> bool:
        """Whether 0-based ``epoch`` belongs to the diversity stage."""
        end = self.epochs - self.polish_epochs
        return end - self.diversity_epochs <= epoch < end

    def lr_factor(self, epoch: int, step: int, steps: int) -> float:
        """Multiplier of every learning rate at mini-batch ``step`` of ``steps`` in 0-based ``epoch``: 1, then a
        cosine from 1 towards 0 over the last ``lr_decay_epochs`` epochs."""
        start = self.epochs - self.lr_decay_epochs
        if self.lr_decay_epochs == 0 or epoch < start:
            return 1.0
        progress = ((epoch - start) * steps + step) / (self.lr_decay_epochs * steps)
        return 0.5 * (1.0 + math.cos(math.pi * progress))
