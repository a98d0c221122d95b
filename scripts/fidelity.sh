#!/usr/bin/env bash
# Decode and print fidelity of the simulated rig under skin, light and motion: one scan per
# case, measured against the simulator's truth, printed as a markdown table of
# docs/algorithms.md.
#
#   scripts/fidelity.sh [BASE.toml]              # the presets and each effect of "typical" alone
#   scripts/fidelity.sh --schedules [BASE.toml]  # the schedule trade-off: steps and fringe
#                                                # frequency under "typical", still and moving
#
# BASE is a config the cases are appended to (default: the built-in rig, config/sim.toml; e.g.
# tests/data/small-rig.toml for the small test rig). Needs the release binary (cargo build
# --release) and python3 for reading the reports. A case with motion renders every frame at its
# own pose: on the default rig about 75 s per such scan on 2 cores, 15 s for a still one.
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
bin="$root/target/release/rollscan"
mode=effects
if [ "${1:-}" = "--schedules" ]; then mode=schedules; shift; fi
base="${1:-}"
[ -x "$bin" ] || { echo "fidelity.sh: build first: cargo build --release" >&2; exit 1; }
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT

if [ "$mode" = effects ]; then
cases=(
  'ideal|'
  'typical|[sim]\npreset = "typical"\n'
  'hard|[sim]\npreset = "hard"\n'
  'scatter (blue, d'"'"'Eon)|[sim.skin]\nlight = "blue"\nscatter_scale = 1.0\n'
  'scatter (white)|[sim.skin]\nlight = "white"\nscatter_scale = 1.0\n'
  'specular (f0 0.028)|[sim.skin]\nspecular_f0 = 0.028\nspecular_exponent = 20.0\n'
  'ambient 20 DN + albedo 0.35–0.7|[sim.render]\nambient_dn = 20.0\n[sim.finger]\nalbedo_min = 0.35\nalbedo_max = 0.7\n'
  'defocus (2 mm pupil, focus 110 mm)|[sim.render]\naperture_mm = 2.0\nfocus_mm = 110.0\n'
  'drift 0.3 mm/s + tremor 10 µm|[sim.motion]\ndrift_mm_s = [0.3, 0.1, 0.2]\ntremor_um = 10.0\ntremor_hz = 10.0\n'
  'typical, still|[sim]\npreset = "typical"\n[sim.motion]\ndrift_mm_s = [0.0, 0.0, 0.0]\ntremor_um = 0.0\n'
)
else
cases=(
  '1/8/64 × 3 steps (9 frames, finest 14 px), still|[sim]\npreset = "typical"\n[sim.motion]\ndrift_mm_s = [0.0, 0.0, 0.0]\ntremor_um = 0.0\n[patterns]\nlevels = [{ periods = 1.0, steps = 3 }, { periods = 8.0, steps = 3 }, { periods = 64.0, steps = 3 }]\n'
  '1/8/64 × 3 steps (9 frames, finest 14 px), moving|[sim]\npreset = "typical"\n[patterns]\nlevels = [{ periods = 1.0, steps = 3 }, { periods = 8.0, steps = 3 }, { periods = 64.0, steps = 3 }]\n'
  '1/8/64 × 4 steps (12 frames, default), still|[sim]\npreset = "typical"\n[sim.motion]\ndrift_mm_s = [0.0, 0.0, 0.0]\ntremor_um = 0.0\n[patterns]\nlevels = [{ periods = 1.0, steps = 4 }, { periods = 8.0, steps = 4 }, { periods = 64.0, steps = 4 }]\n'
  '1/8/64 × 4 steps (12 frames, default), moving|[sim]\npreset = "typical"\n[patterns]\nlevels = [{ periods = 1.0, steps = 4 }, { periods = 8.0, steps = 4 }, { periods = 64.0, steps = 4 }]\n'
  '1/8/64 × 6 steps (18 frames), still|[sim]\npreset = "typical"\n[sim.motion]\ndrift_mm_s = [0.0, 0.0, 0.0]\ntremor_um = 0.0\n[patterns]\nlevels = [{ periods = 1.0, steps = 6 }, { periods = 8.0, steps = 6 }, { periods = 64.0, steps = 6 }]\n'
  '1/8/64 × 6 steps (18 frames), moving|[sim]\npreset = "typical"\n[patterns]\nlevels = [{ periods = 1.0, steps = 6 }, { periods = 8.0, steps = 6 }, { periods = 64.0, steps = 6 }]\n'
  '1/8/64 × 8 steps (24 frames), still|[sim]\npreset = "typical"\n[sim.motion]\ndrift_mm_s = [0.0, 0.0, 0.0]\ntremor_um = 0.0\n[patterns]\nlevels = [{ periods = 1.0, steps = 8 }, { periods = 8.0, steps = 8 }, { periods = 64.0, steps = 8 }]\n'
  '1/8/64 × 8 steps (24 frames), moving|[sim]\npreset = "typical"\n[patterns]\nlevels = [{ periods = 1.0, steps = 8 }, { periods = 8.0, steps = 8 }, { periods = 64.0, steps = 8 }]\n'
  '1/4/32 × 4 steps (finest 28 px), still|[sim]\npreset = "typical"\n[sim.motion]\ndrift_mm_s = [0.0, 0.0, 0.0]\ntremor_um = 0.0\n[patterns]\nlevels = [{ periods = 1.0, steps = 4 }, { periods = 4.0, steps = 4 }, { periods = 32.0, steps = 4 }]\n'
  '1/4/32 × 4 steps (finest 28 px), moving|[sim]\npreset = "typical"\n[patterns]\nlevels = [{ periods = 1.0, steps = 4 }, { periods = 4.0, steps = 4 }, { periods = 32.0, steps = 4 }]\n'
  '1/6/48 × 4 steps (finest 19 px), still|[sim]\npreset = "typical"\n[sim.motion]\ndrift_mm_s = [0.0, 0.0, 0.0]\ntremor_um = 0.0\n[patterns]\nlevels = [{ periods = 1.0, steps = 4 }, { periods = 6.0, steps = 4 }, { periods = 48.0, steps = 4 }]\n'
  '1/6/48 × 4 steps (finest 19 px), moving|[sim]\npreset = "typical"\n[patterns]\nlevels = [{ periods = 1.0, steps = 4 }, { periods = 6.0, steps = 4 }, { periods = 48.0, steps = 4 }]\n'
  '1/10/100 × 4 steps (finest 9 px), still|[sim]\npreset = "typical"\n[sim.motion]\ndrift_mm_s = [0.0, 0.0, 0.0]\ntremor_um = 0.0\n[patterns]\nlevels = [{ periods = 1.0, steps = 4 }, { periods = 10.0, steps = 4 }, { periods = 100.0, steps = 4 }]\n'
  '1/10/100 × 4 steps (finest 9 px), moving|[sim]\npreset = "typical"\n[patterns]\nlevels = [{ periods = 1.0, steps = 4 }, { periods = 10.0, steps = 4 }, { periods = 100.0, steps = 4 }]\n'
)
fi

echo "| case | outcome | decoded | fringe-order errors | coord RMS px | depth RMS µm | ridge amplitude | motion px (max) | print NCC: height / texture / fused |"
echo "|---|---|---|---|---|---|---|---|---|"
for c in "${cases[@]}"; do
  name="${c%%|*}"
  cfg="$work/case.toml"
  # Every case prints the fused signal, so one scan gives all three signals' NCC.
  { [ -n "$base" ] && cat "$base"; printf '\n'; printf "${c#*|}"; printf '\n[unwrap]\nridge_signal = "fused"\n'; } > "$cfg"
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
u = r.get("unwrap", {})
ncc = " / ".join(f"{u[k]:.3f}" if u.get(k) is not None else "–"
                 for k in ("print_ncc_height", "print_ncc_texture", "print_ncc"))
print(f"| {name} | ok | {a['decoded_fraction'] * 100:.2f}% | {a['fringe_order_errors']} | "
      f"{a['proj_coord_rms_px']:.3f} | {a['depth_rms_um']:.1f} | ×{a['ridge_amplitude_ratio']:.3f} | "
      f"{motion:.2f} | {ncc} |")
EOF
done
