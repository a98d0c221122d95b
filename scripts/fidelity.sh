#!/usr/bin/env bash
# Decode and print fidelity of the simulated rig under skin, light and motion: one scan per
# case (the presets, and each effect of "typical" alone), measured against the simulator's
# truth, printed as the markdown table of docs/algorithms.md ("Fidelity under skin, light and
# motion").
#
#   scripts/fidelity.sh [BASE.toml]     # default: the built-in rig (config/sim.toml)
#
# BASE is a config the cases are appended to (e.g. tests/data/small-rig.toml for the small
# test rig). Needs the release binary (cargo build --release) and python3 for reading the
# reports. A case with motion renders every frame at its own pose: on the default rig about
# 75 s per such scan on 2 cores, 15 s for a still one.
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
bin="$root/target/release/rollscan"
base="${1:-}"
[ -x "$bin" ] || { echo "fidelity.sh: build first: cargo build --release" >&2; exit 1; }
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT

cases=(
  'ideal|'
  'typical|[sim]\npreset = "typical"\n'
  'hard|[sim]\npreset = "hard"\n'
  'scatter (blue, d'"'"'Eon)|[sim.skin]\nlight = "blue"\nscatter_scale = 1.0\n'
  'scatter (white)|[sim.skin]\nlight = "white"\nscatter_scale = 1.0\n'
  'specular (f0 0.028)|[sim.skin]\nspecular_f0 = 0.028\nspecular_exponent = 20.0\n'
  'ambient 20 DN + albedo 0.35–0.7|[sim.render]\nambient_dn = 20.0\n[sim.finger]\nalbedo_min = 0.35\nalbedo_max = 0.7\n'
  'drift 0.3 mm/s + tremor 10 µm|[sim.motion]\ndrift_mm_s = [0.3, 0.1, 0.2]\ntremor_um = 10.0\ntremor_hz = 10.0\n'
  'typical, still|[sim]\npreset = "typical"\n[sim.motion]\ndrift_mm_s = [0.0, 0.0, 0.0]\ntremor_um = 0.0\n'
)

echo "| case | outcome | decoded | fringe-order errors | coord RMS px | depth RMS µm | ridge amplitude | motion px (max) | print NCC |"
echo "|---|---|---|---|---|---|---|---|---|"
for c in "${cases[@]}"; do
  name="${c%%|*}"
  cfg="$work/case.toml"
  { [ -n "$base" ] && cat "$base"; printf '\n'; printf "${c#*|}"; } > "$cfg"
  spool="$work/spool"
  rm -rf "$spool"
  set +e
  err="$("$bin" --config "$cfg" scan -q --out "$spool" 2>&1 >/dev/null)"
  status=$?
  set -e
  report="$(ls -d "$spool"/scan-*/report.json 2>/dev/null | head -1 || true)"
  NAME="$name" STATUS="$status" ERR="$err" REPORT="$report" python3 - <<'EOF'
import json, os
name, status, err, report = (os.environ[k] for k in ("NAME", "STATUS", "ERR", "REPORT"))
if not report:
    why = err.strip().splitlines()[-1].split(" ERROR ", 1)[-1] if err.strip() else f"exit {status}"
    print(f"| {name} | failed: {why.replace('|', '/')} | – | – | – | – | – | – | – |")
    raise SystemExit
r = json.load(open(report))
a = r["decode"]["all"]
motion = max((abs(m) for c in r["cameras"] for m in c["decode"].get("motion_px", [])), default=0.0)
ncc = r.get("unwrap", {}).get("print_ncc")
ncc = f"{ncc:.3f}" if ncc is not None else "–"
print(f"| {name} | ok | {a['decoded_fraction'] * 100:.2f}% | {a['fringe_order_errors']} | "
      f"{a['proj_coord_rms_px']:.3f} | {a['depth_rms_um']:.1f} | ×{a['ridge_amplitude_ratio']:.3f} | "
      f"{motion:.2f} | {ncc} |")
EOF
done
