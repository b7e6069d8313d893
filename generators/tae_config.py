"""TAE's configuration: network sizes, the car-following rollout's options and the fitted aggressiveness prior
(:class:`TAEConfig`, stored in every checkpoint's metadata)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

from generators.car_following import SUBSTEP_S

N_INTENTIONS = 3
VARIANTS = ("tae", "vanilla")


#: The rollout's numeric options: (field, whether a value is allowed, the allowed values in words).
_RANGES = (
    ("desired_speed_margin", lambda v: 0.0 <= v <= 10.0, "within [0, 10] m/s"),
    ("braking_relax_s", lambda v: v == 0 or SUBSTEP_S <= v <= 5.0, f"0 (off) or within [{SUBSTEP_S}, 5] s"),
    ("braking_urgency_power", lambda v: 0.0 <= v <= 4.0, "0 (off) or within (0, 4]"),
    ("relax_headway_ratio", lambda v: v == 0 or 0.1 <= v <= 2.0, "0 (off) or within [0.1, 2]"),
    ("approach_speed_mps", lambda v: 0.0 <= v <= 15.0, "0 (off) or within (0, 15] m/s"),
    ("cut_in_braking_mps2", lambda v: v == 0 or 0.5 <= v <= 8.0, "0 (off) or within [0.5, 8] m/s^2"),
)


@dataclass(frozen=True)
class TAEConfig:
    """Network sizes and the fitted aggressiveness prior.

    Attributes:
        variant: ``"tae"`` or ``"vanilla"`` (single Gaussian latent baseline).
        feature_dim: size of the per-agent context feature x (the paper: 128).
        actor_channels: channels of the history CNN.
        lane_dim: size of lane-node features.
        lane_layers: rounds of lane-graph message passing.
        gauss_dim: size of the remaining latent z_gauss (the paper: 6; the vanilla AAE uses gauss_dim + 4).
        decoder_hidden: width of the decoder's hidden layers.
        decoder_context_dim: size of the projection of x the decoder also sees (0 = latents only).
        decoder_headway_input: the decoder's fully-connected layers also see the aggressiveness score u, not only
            the rollout through tau, so a driver's desired speed and response time can go with its headway (off by
            default, as in checkpoints of 0.2.0 and before; package 0.3.0's bundled checkpoint has it on).
        desired_speed_margin: centre of the decoded desired speed above the present speed (m/s); the decoder
            moves it by up to +-5 m/s. Training moves it too: a follower that wants to go faster speeds up
            whenever its headway is misjudged short, so the prediction loss pulls followers' desired speed to
            their present one whatever the centre (0 in checkpoints of 0.2.0 and before; see the README).
        braking_relax_s: longest relaxation time (s) of the rollout when the follower slows down, so a driver
            brakes promptly for a closing gap however slowly it speeds up; 0 = the decoded relaxation time either
            way (as in checkpoints of 0.2.0 and before). Otherwise at least one rollout substep (0.3 s).
        braking_urgency_power: slowing down, the rollout's relaxation time is multiplied by
            ``(v_target / v) ** p``, so a driver brakes gently when a little too fast and promptly when far too
            fast for its gap (the intelligent driver model's (s*/s)^2 in spirit); 0 = off (as in checkpoints of
            0.2.0 and before), else within (0, 4].
        velocity_difference: the rollout also relaxes the follower's speed toward its leader's with the gain that
            makes it string-stable for every tau and relaxation time (a speed dip shrinks along a platoon; see
            :mod:`generators.car_following`); steady following keeps time headway tau, and free flow and no leader
            are unchanged. Off = the plain optimal-velocity law, unstable when the relaxation time exceeds tau / 2
            (as in checkpoints of 0.3.0 and before).
        relax_headway_ratio: the rollout's relaxation times (accelerating and braking) are at most this multiple of
            tau (at least one substep), so a driver commanded a short headway also responds fast enough to reach it
            (the learned relaxation times run to 1.6 tau at +1.5 sigma); 0 = off (as in checkpoints of 0.3.0 and
            before), else within [0.1, 2].
        approach_speed_mps: behind a leader the rollout's target speed is at least the leader's speed plus this
            (m/s), capped by ``gap / tau`` as ever, so a follower commanded a shorter headway than it keeps closes up
            to it whatever its decoded desired speed (the prediction loss pulls that to the present speed); 0 = off
            (as in checkpoints of 0.3.0 and before), else within (0, 15].
        cut_in_braking_mps2: behind a leader that is not slower than the follower, the rollout's braking is
            soft-limited at this (m/s^2) instead of 8, as the ACC model's constant-acceleration heuristic brakes
            gently for a car that cuts in at the follower's speed; 0 = off (as in checkpoints of 0.3.0 and before).
        kinematic_sampling: the rollout's 0.1 s samples lie on its constant-acceleration substeps, so a plan's speed
            is continuous; off = linear between substeps (as in checkpoints of 0.3.0 and before), whose speed jumps
            every 0.3 s and whose acceleration spikes to 3x the rollout's.
        intention_headway_input: the intention head also sees the aggressiveness score u (one linear layer over the
            encoder trunk's output and u), so a commanded score changes the intention probabilities
            (:meth:`TAE.intention_logits`); off as in checkpoints of 0.3.0 and before.
        lane_kinematics_input: the context feature x also reads :func:`generators.tae_features.lane_kinematics`
            (the target's lateral offset and velocities relative to its nearest lane segment); off as in
            checkpoints of 0.3.0 and before.
        refiner: a second decoder stage (:meth:`TAE.refinement`) corrects the plan from the context x, the intention
            and remaining latents and the plan decoded at the window's own encoded score, which the first stage
            cannot see; the correction does not depend on the score a caller commands, so the aggressiveness knob
            moves the plan exactly as without it. Both variants (the vanilla AAE's reads its own plan); off as in
            checkpoints of 0.3.0 and before.
        future_steps, history_steps: trajectory lengths at 10 Hz.
        agg_mu, agg_sigma: log-normal prior of the time headway (mean and std of ln tau, tau in s).
        intention_prior: class frequencies of keep, left, right (the categorical prior).
    """

    variant: str = field(
        default="tae",
        metadata={
            "choices": VARIANTS,
            "help": "tae, or vanilla (the baseline AAE: one Gaussian latent, no semi-supervision)",
        },
    )
    feature_dim: int = 128
    actor_channels: int = field(default=32, metadata={"help": "channels of the history CNN (default 32)"})
    lane_dim: int = field(default=32, metadata={"help": "lane-node feature size (default 32)"})
    lane_layers: int = 2
    gauss_dim: int = 6
    decoder_hidden: int = 128
    decoder_context_dim: int = 16
    decoder_headway_input: bool = field(
        default=False,
        metadata={
            "negatable": True,
            "help": "let the decoder's layers also see the aggressiveness score, not only the rollout's headway "
            "(default off; the bundled checkpoint's recipe turns it on, see the README)",
        },
    )
    desired_speed_margin: float = field(
        default=0.0,
        metadata={
            "help": "centre of the decoded desired speed above the present speed, m/s (default 0; the decoder moves "
            "it by up to +-5)"
        },
    )
    braking_relax_s: float = field(
        default=0.0,
        metadata={
            "flag": "--braking-relax",
            "help": "longest relaxation time of the car-following rollout when slowing down, s (default 0: the "
            "decoded one either way; else 0.3 to 5)",
        },
    )
    braking_urgency_power: float = field(
        default=0.0,
        metadata={
            "flag": "--braking-urgency",
            "metavar": "P",
            "help": "slowing down, the rollout's relaxation time is multiplied by (target speed / speed)^P: gentle "
            "when a little too fast, prompt when far too fast for the gap (default 0: off; else up to 4)",
        },
    )
    velocity_difference: bool = field(
        default=False,
        metadata={
            "negatable": True,
            "help": "add a velocity-difference term to the car-following rollout, with the gain that makes platoons "
            "string-stable for every headway and relaxation time (default off: the plain optimal-velocity law)",
        },
    )
    relax_headway_ratio: float = field(
        default=0.0,
        metadata={
            "flag": "--relax-headway-ratio",
            "metavar": "C",
            "help": "cap the car-following relaxation times at C times the headway tau, so a commanded short "
            "headway is reached within the horizon (default 0: off; else 0.1 to 2)",
        },
    )
    approach_speed_mps: float = field(
        default=0.0,
        metadata={
            "flag": "--approach-speed",
            "metavar": "MPS",
            "help": "behind a leader, the car-following target speed is at least the leader's speed plus MPS m/s "
            "(still capped by gap / headway), so a follower closes up to a commanded headway (default 0: off; else "
            "up to 15)",
        },
    )
    cut_in_braking_mps2: float = field(
        default=0.0,
        metadata={
            "flag": "--cut-in-braking",
            "metavar": "B",
            "help": "behind a leader that is not slower, the car-following rollout brakes at most about B m/s^2, so "
            "a driver cut in on lets the gap open instead of braking to its headway (default 0: off; else 0.5 to 8)",
        },
    )
    kinematic_sampling: bool = field(
        default=False,
        metadata={
            "negatable": True,
            "help": "sample the car-following rollout on its constant-acceleration substeps, so plans have a "
            "continuous speed (default off: linear between 0.3 s substeps)",
        },
    )
    intention_headway_input: bool = field(
        default=False,
        metadata={
            "negatable": True,
            "help": "condition the intention head on the aggressiveness score, so the score knob moves lane-change "
            "probabilities (default off)",
        },
    )
    lane_kinematics_input: bool = field(
        default=False,
        metadata={
            "negatable": True,
            "help": "the context feature also reads the target's lateral offset and velocity relative to its lane "
            "(the drift that precedes a lane change; default off)",
        },
    )
    refiner: bool = field(
        default=False,
        metadata={
            "negatable": True,
            "help": "add a decoder stage that corrects the plan from the context and the plan at the window's "
            "encoded score (the same correction whatever score is commanded; default off)",
        },
    )
    future_steps: int = 30
    history_steps: int = 20
    agg_mu: float = 1.0
    agg_sigma: float = 0.3
    intention_prior: tuple[float, float, float] = (0.9, 0.05, 0.05)

    def __post_init__(self) -> None:
        if self.variant not in VARIANTS:
            raise ValueError(f"variant must be one of {VARIANTS}, got {self.variant!r}")
        for name in (
            "feature_dim",
            "actor_channels",
            "lane_dim",
            "gauss_dim",
            "decoder_hidden",
            "future_steps",
            "history_steps",
        ):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
        if self.actor_channels % 2:
            raise ValueError(f"actor_channels must be even, got {self.actor_channels}")
        if self.decoder_context_dim < 0:
            raise ValueError(f"decoder_context_dim must be >= 0, got {self.decoder_context_dim!r}")
        for name, ok, allowed in _RANGES:
            value = getattr(self, name)
            if not (isinstance(value, int | float) and ok(value)):
                raise ValueError(f"{name} must be {allowed}, got {value!r}")
            object.__setattr__(self, name, float(value))
        for name in (
            "velocity_difference",
            "kinematic_sampling",
            "intention_headway_input",
            "lane_kinematics_input",
            "refiner",
        ):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name} must be true or false, got {getattr(self, name)!r}")
        if not self.agg_sigma > 0:
            raise ValueError(f"agg_sigma must be > 0, got {self.agg_sigma!r}")
        prior = tuple(float(p) for p in self.intention_prior)
        if len(prior) != N_INTENTIONS or min(prior) <= 0:
            raise ValueError(f"intention_prior must be 3 positive frequencies, got {self.intention_prior!r}")
        object.__setattr__(self, "intention_prior", prior)

    @property
    def latent_dim(self) -> int:
        """Total latent size (10 for the paper's sizes, both variants)."""
        return N_INTENTIONS + 1 + self.gauss_dim

    def to_dict(self) -> dict:
        """Plain-JSON form."""
        d = asdict(self)
        d["intention_prior"] = list(self.intention_prior)
        return d

    @classmethod
    def from_dict(cls, data: dict) -> TAEConfig:
        """Inverse of :meth:`to_dict`; unknown keys raise ``ValueError``, missing ones take the defaults."""
        unknown = sorted(set(data) - set(cls.__dataclass_fields__))
        if unknown:
            raise ValueError(f"unknown TAEConfig keys {unknown}; allowed: {sorted(cls.__dataclass_fields__)}")
        d = dict(data)
        if "intention_prior" in d:
            d["intention_prior"] = tuple(d["intention_prior"])
        return cls(**d)
