"""The settings of an echo state network, validated once."""
from __future__ import annotations

from dataclasses import asdict, dataclass

from .activations import ACTIVATIONS
from .errors import ConfigError
from .validate import Mode, check_choice, check_int, check_number, check_positive, plain
from .validate import setting as _f


class Start(Mode):
    """How a reservoir starts a sequence: from the zero state, or warmed up on its first input
    held (the state it would have reached had that input been applied for long): see
    :meth:`~esn_torch.ESN.initial_state`."""

    ZERO = "zero"
    WARM = "warm"


@dataclass(frozen=True)
class ESNConfig:
    """Constructor settings of :class:`~esn_torch.ESN` (see its docstring for the math).

    The defaults are what controlled best in this project's measurements (a small, slow
    reservoir with a firm ridge, warm-started: ``docs/benchmarks.md``); the paper's own
    settings are ``reservoir_size=1500, degree=3, spectral_radius=1, leak_rate=0.4,
    input_scaling=1, ridge=1e-4, start="zero"`` (``configs/paper.json``).

    Every rule on them is checked here, once: a bad value raises
    :class:`~esn_torch.ConfigError` naming the field. Each field's one-line help is in
    its metadata (``dataclasses.fields(ESNConfig)[i].metadata["help"]``).
    """

    reservoir_size: int = _f(200, "reservoir units N_r (the paper: 1500); 0 = the memoryless readout on [1; z~]")
    degree: int = _f(7, "incoming connections per reservoir unit (the paper: 3, its 'sparsity = 3')")
    spectral_radius: float = _f(0.8, "spectral radius of the reservoir matrix (the paper: 1)")
    leak_rate: float = _f(0.05, "leak rate a in (0, 1] (the paper: 0.4)")
    fast_units: float = _f(0.0, "share of the reservoir's units, in [0, 1), that step with leak rate 1 (memoryless: "
                                "they answer the input at once) beside the others' leak_rate")
    input_scaling: float = _f(1.5, "scale of the input weights (inputs are normalised to zero mean, unit std)")
    bias_scaling: float = _f(0.2, "scale of the reservoir bias")
    ridge: float = _f(8.0, "ridge penalty beta of the readout (the paper: 1e-4; with a selected ridge, "
                           "the one chosen)")
    input_to_readout: bool = _f(True, "feed the normalised input straight to the readout too")
    input_ridge_factor: float = _f(1.0, "the ridge on the readout's direct input weights, as a factor of the ridge "
                                        "(the bias and the reservoir's weights take the ridge itself)")
    activation: str = _f("tanh", "reservoir activation", choices=tuple(ACTIVATIONS))
    seed: int = _f(0, "seed of the random weights")
    start: Start = _f(Start.WARM, "reservoir start of each sequence: 'warm' (settled on the input held before it, "
                            "so no step needs washing out) or 'zero' (the paper's)", choices=Start)

    def __post_init__(self) -> None:
        check_int("reservoir_size", self.reservoir_size, 0)
        check_int("degree", self.degree, 1, self.reservoir_size or None)     # no reservoir: unused
        check_positive("spectral_radius", self.spectral_radius)
        check_number("leak_rate", self.leak_rate, low=0.0, high=1.0, low_open=True)
        check_number("fast_units", self.fast_units, low=0.0, high=1.0, high_open=True)
        check_positive("input_scaling", self.input_scaling)
        check_positive("bias_scaling", self.bias_scaling, allow_zero=True)
        check_positive("ridge", self.ridge)
        check_positive("input_ridge_factor", self.input_ridge_factor)
        if not isinstance(self.input_to_readout, bool):
            raise ConfigError(f"input_to_readout must be a bool, got {self.input_to_readout!r}",
                              field="input_to_readout")
        if self.reservoir_size == 0 and not self.input_to_readout:
            raise ConfigError("a readout with no reservoir (reservoir_size 0) needs input_to_readout=True",
                              field="input_to_readout")
        check_choice("activation", self.activation, tuple(ACTIVATIONS))
        check_int("seed", self.seed, 0)
        Start.parse("start", self.start)

    def as_dict(self) -> dict:
        """The settings as plain data (``start`` as its name)."""
        return asdict(self, dict_factory=plain)
