# Shell helpers the experiment scripts share; `source experiments/common.sh` from the repository root.

finished() {  # finished <run>: its checkpoint has reached its configured steps
  "${PY:-.venv/bin/python}" -c 'import json, sys; c = json.load(open(sys.argv[1] + "/checkpoint.json")); sys.exit(c["step"] < c["config"]["steps"])' "$1"
}
