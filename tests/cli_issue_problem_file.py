"""The TCL safety problem file (TOML) of the CLI issue, verbatim, as ``EXAMPLE``: the CLI and
config tests check that it works as written."""

EXAMPLE = """\
[data]
path = "tcl.csv"                 # CSV with a header row; also .npz with arrays of these names
state = ["temp"]                 # column names of the state
action = ["on"]                  # column names of the action
next_state = ["temp_next"]       # column names of the next state

[kernel]                         # optional; defaults are the library's recommended ones
state = { type = "gaussian", gamma = 100.0 }
action = { type = "delta" }
combine = "product"

[embedding]
regularization = "auto"          # or a number
convention = "unscaled"          # (K + λI); "paper" is (K + mλI)

[problem]
type = "safety"                  # or "cost"
horizon = 18                     # transitions: states x_0..x_18 must stay in the safe set
safe_set = { lower = [19.0], upper = [22.0] }
actions = [[0.0], [1.0]]

[ambiguity]
type = "mmd-ball"                # "nominal", "mmd-ball"; more as they land
radii = [0.0, 0.01, 0.05]

[output]
grid = { lower = [18.0], upper = [23.0], points = [35] }
"""
