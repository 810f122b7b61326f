"""ModNN's layout: the order of every input column, state and parameter, in one place.

The training model (service.ml.models), the features (service.ml.data), the control law's inputs
(service.ml.policy) and the decision's fast path (service.ml.serving, including its compiled
kernels, which index these positions directly) all read these names; change one here and
tests/ml/test_layout.py and the random-weight comparisons of tests/ml/test_serving.py say what else
must follow. No imports: a kernel may read the integers as compile-time constants.
"""

from __future__ import annotations

# The external module's per-step inputs (scaled; time of day as sin/cos of the local hour at the
# interval's end) and the internal module's.
EXT_FEATURES = ("outdoor_temp", "solar", "hour_sin", "hour_cos")
INT_FEATURES = ("occupancy", "hour_sin", "hour_cos")
N_EXT = len(EXT_FEATURES)
N_INT = len(INT_FEATURES)
EXT_OUTDOOR = EXT_FEATURES.index("outdoor_temp")
EXT_SOLAR = EXT_FEATURES.index("solar")
EXT_SIN = EXT_FEATURES.index("hour_sin")
EXT_COS = EXT_FEATURES.index("hour_cos")
INT_OCCUPANCY = INT_FEATURES.index("occupancy")

# The encoder and the current cell of each module see its features followed by these measured columns.
ENCODER_EXTRAS = ("zone_temp", "hvac_power")

# The fast path merges the two modules' GRUs into one per stage. Merged encoder input:
# [external features, internal features, zone temp, HVAC power]; merged decoder input: [external,
# internal]. The *_COLS are each module's own columns in the merged input, in its own order.
MERGED_ENCODER_INPUTS = (*EXT_FEATURES, *INT_FEATURES, *ENCODER_EXTRAS)
MERGED_DECODER_INPUTS = (*EXT_FEATURES, *INT_FEATURES)
ENC_EXT_COLS = (*range(N_EXT), N_EXT + N_INT, N_EXT + N_INT + 1)
ENC_INT_COLS = (*range(N_EXT, N_EXT + N_INT), N_EXT + N_INT, N_EXT + N_INT + 1)
DEC_EXT_COLS = tuple(range(N_EXT))
DEC_INT_COLS = tuple(range(N_EXT, N_EXT + N_INT))
# The merged hidden state is [external half, internal half]; each GRU's gates in torch's order.
MERGED_HALVES = ("external", "internal")
GRU_GATES = ("r", "z", "n")

# The linear envelope: state 0 is the zone air, state 1 the hidden mass (with envelope_nodes = 2).
ENVELOPE_STATES = ("air", "mass")
# ModNN.envelope_raw holds one raw value per rate, in this order; each rate is bound * sigmoid(raw).
ENVELOPE_RATES = ("a_out", "a_am", "a_ma", "a_mo")  # air <- outdoor, air <- mass, mass <- air, mass <- outdoor
INIT_ENVELOPE_RATES = (0.01, 0.1, 0.01, 0.01)  # per step: time constants of hours to a day

# The control law's input vector, in blocks: (name, length) with H history steps and F horizon steps.
POLICY_INPUT_BLOCKS = (
    ("hist_temp", "H"), ("hist_u", "H"),  # measured history, scaled as the encoder sees it
    ("outdoor_temp", "F"), ("solar", "F"), ("occupancy", "F"),  # forecasts over the horizon
    ("upper_c", "F"),  # the comfort band's upper bound, scaled as a temperature
    ("price", "F"),  # the price signal divided by the peak price
    ("hour_sin", 1), ("hour_cos", 1),  # time of day at the decision point
)


def policy_input_size(history_steps: int, horizon_steps: int) -> int:
    """Length of the control law's input vector (the sum of POLICY_INPUT_BLOCKS)."""
    sizes = {"H": history_steps, "F": horizon_steps}
    return sum(sizes.get(n, n) if isinstance(n, str) else n for _, n in POLICY_INPUT_BLOCKS)
