#!/usr/bin/env bash
# Runs the vehicle recipe of docs/vehicle.md, step by step as written there, against the simulator instead of
# a vehicle, with a real gpsd reading both the simulated GNSS receiver and compassd's NMEA, and checks that
# gpsd's clients get ATT (heading, pitch, roll) from compassd while the vehicle drives.
#
#   cargo build --release -p compassd
#   tools/vehicle_recipe.sh [seconds]      # seconds of the drive watched with gpspipe, default 60
#
# What differs from the recipe, and why:
#   - paths and ports: the module is $tmp/compass0 (the simulator's pty link, re-pointed at each step's
#     simulator) instead of /dev/compass0, the GNSS receiver the simulator's second pty instead of
#     /dev/ttyACM0, gpsd and compassd's NMEA on free loopback ports, the state directory and the control socket
#     in $tmp; the config is passed with --config (the recipe's file is /etc/compassd/compassd.toml, which every
#     command reads by default);
#   - the simulated world is made to agree with the World Magnetic Model at the recipe's position (the
#     scenarios' own field, dip and declination are replaced by the model's there, as compassd computes them, and
#     the drive starts there), so
#     that the recipe's `[location]` gives the calibrations the field the simulated module sees, as a real place
#     gives a real module;
#   - the bench and the swing run the simulator at 10x real time (--speed 10); the drive runs in real time
#     (gpsd stamps fixes with the wall clock).
# Steps (docs/vehicle.md's numbers): 1 the config, checked; 2 the bench calibration (scenarios/vehicle-bench.toml,
# hand-held poses, written to the simulated module's flash); 3 the swing live (scenarios/vehicle.toml,
# `compassd --calibrate --vehicle`), and the offline alternative (`compassd record` then `compassd swing`);
# 4 `compassd run`; 5 gpsd with the GNSS receiver and compassd's NMEA; 6 gpspipe: ATT with heading, pitch and
# roll, and `compassd status` for how the heading is made.
# Environment: COMPASSD (the binary; default $CARGO_TARGET_DIR or target, release), LAT and LON (the position,
# default 45.76, 4.84), SEED (the drive's, default 7), OFFLINE_SWING (default 1: also try record + swing),
# GPSD_FIRST=1 (gpsd started before compassd, then `gpsdctl add` hands it compassd's source: docs/vehicle.md step
# 5's remedy), KEEP=1 keeps the temporary directory.
set -euo pipefail

seconds=${1:-60}
repo=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
bin=${COMPASSD:-${CARGO_TARGET_DIR:-$repo/target}/release/compassd}
seed=${SEED:-7}
offline_swing=${OFFLINE_SWING:-1}
gpsd_first=${GPSD_FIRST:-0}
. "$repo/tools/service_lib.sh" recipe
gpspipe_bin=$(command -v gpspipe || true)
[[ -n $gpspipe_bin ]] || { echo "gpspipe is not installed (apt-get install gpsd-clients)" >&2; exit 1; }
gpsdctl_bin=$(command -v gpsdctl || echo /usr/sbin/gpsdctl)
# The recipe's position (docs/vehicle.md), where the simulated drive starts too. Lyon's World Magnetic Model field
# (47.7 µT, dip 61.7°) is near the vehicle scenarios' own (48.5 µT, 62°); at Amsterdam's (LAT=52.37 LON=4.90: 49.6 µT,
# dip 67.5°) the live swing of scenarios/vehicle.toml ends short of its target (0.27° after its 36 stops, target
# 0.2°; reported with issue 29), so the recipe's step 3 fails there.
lat=${LAT:-45.76} lon=${LON:-4.84}
failed=0
check() { # check WHAT CONDITION...: prints ok/FAILED and remembers a failure
    local what=$1; shift
    if "$@"; then echo "ok: $what"; else echo "FAILED: $what" >&2; failed=1; fi
}
step() { echo; echo "== $*"; }

# The World Magnetic Model at the position, as compassd computes it: from a calibration at --lat/--lon.
"$bin" calibrate --input "$repo/examples/handheld.csv" --lat "$lat" --lon "$lon" --output "$tmp/wmm.toml" \
    >"$tmp/wmm.log" 2>&1 || { cat "$tmp/wmm.log" >&2; echo "no WMM field from compassd calibrate" >&2; exit 1; }
read -r wmm_field wmm_dip wmm_decl < <(python3 - "$tmp/wmm.toml" <<'EOF'
import sys, tomllib
c = tomllib.load(open(sys.argv[1], "rb"))["conditions"]
print(c["field_ut"], c["wmm_dip_deg"], c["declination_deg"])
EOF
)
echo "the World Magnetic Model at $lat, $lon today: field $wmm_field µT, dip $wmm_dip°, declination $wmm_decl°"
for s in vehicle-bench vehicle drive; do
    python3 - "$repo/scenarios/$s.toml" "$tmp/$s.toml" "$wmm_field" "$wmm_dip" "$wmm_decl" "$lat" "$lon" <<'EOF'
import re, sys
src, dst, f, d, dec, lat, lon = sys.argv[1:]
text = open(src).read()
for key, v in (("field_ut", f), ("dip_deg", d), ("declination_deg", dec)):
    text, n = re.subn(rf"(?m)^{key} = .*$", f"{key} = {v}", text, count=1)
    assert n == 1, f"no {key} in {src}"
# A travelling scenario starts at the recipe's position.
for key, v in (("start_lat_deg", lat), ("start_lon_deg", lon)):
    text, n = re.subn(rf"(?m)^{key} = [^\n]*", f"{key} = {v}", text, count=1)
open(dst, "w").write(f"# {src} in the World Magnetic Model's field (tools/vehicle_recipe.sh)\n" + text)
EOF
done

gpsd_port=$(free_port)
nmea_port=$(free_port)
dev=$tmp/compass0

step "1. the config"
# docs/vehicle.md's file, with this run's paths and ports (and [service] in $tmp).
cat >"$tmp/compassd.toml" <<EOF
[device]
port = "$dev"

[location]
source = "gpsd"
gpsd = "127.0.0.1:$gpsd_port"
latitude_deg = $lat
longitude_deg = $lon

[output]
nmea_tcp = "127.0.0.1:$nmea_port"
nmea_ptnthtm = true

[installation]
mount = "None"
vehicle = "land"

[service]
state_dir = "$tmp/state"
control_socket = "$tmp/control.sock"
EOF
cfg=$tmp/compassd.toml
check "compassd config check" "$bin" config check "$cfg"

# Starts `compassd simulate` with the given arguments, its module at $dev; sets sim.
start_sim() {
    rm -f "$dev"
    "$bin" simulate --link "$dev" --flash "$tmp/flash.bin" "$@" >>"$tmp/sim.log" 2>&1 &
    sim=$!; pids+=("$sim")
    wait_for 30 test -e "$dev" || { tail "$tmp/sim.log" >&2; echo "the simulator did not start" >&2; exit 1; }
}

step "2. the bench calibration (hand-held poses; simulator at 10x)"
start_sim --scenario "$tmp/vehicle-bench.toml" --speed 10
if "$bin" --calibrate --config "$cfg" --output-dir "$tmp/bench" >"$tmp/bench.log" 2>&1; then :; else
    echo "exit $?" >>"$tmp/bench.log"
fi
stop "$sim"
grep -E "in force|saved in|predicted" "$tmp/bench.log" | head -5 || true
check "the bench calibration is in force (verified)" grep -q "new calibration is in force (verified)" "$tmp/bench.log"
check "and recorded in the state directory" test -s "$tmp/state/calibration.toml"

if [[ $offline_swing == 1 ]]; then
    step "3b. the swing offline: compassd record, then compassd swing (the card; the file is not written to the module)"
    start_sim --scenario "$tmp/vehicle.toml" --speed 10
    # 150 s of device time: 36 stops of 2-4 s and 3 s moves between them, once round.
    "$bin" record --config "$cfg" --output "$tmp/drive.csv" --seconds 150 >"$tmp/record.log" 2>&1 || true
    stop "$sim"
    tail -3 "$tmp/record.log"
    check "record wrote the drive" test -s "$tmp/drive.csv"
    if "$bin" swing --input "$tmp/drive.csv" --calibration "$tmp/bench/calibration.toml" --lat "$lat" \
        --lon "$lon" --config "$cfg" --output "$tmp/installed.toml" >"$tmp/swing.log" 2>&1; then :; else
        echo "exit $?" >>"$tmp/swing.log"
    fi
    grep -E "residual|written|exit|fail" "$tmp/swing.log" | head -6 || true
    check "swing wrote installed.toml" test -s "$tmp/installed.toml"
fi

step "3. the swing live: compassd --calibrate --vehicle (simulator at 10x)"
start_sim --scenario "$tmp/vehicle.toml" --speed 10 --truth "$tmp/swing-truth.csv"
if "$bin" --calibrate --vehicle --config "$cfg" --output-dir "$tmp/car" >"$tmp/car.log" 2>&1; then :; else
    echo "exit $?" >>"$tmp/car.log"
fi
stop "$sim"
grep -E "in force|stops|residual deviation|exit" "$tmp/car.log" | tail -5 || true
check "the installation is in force (verified)" grep -q "in force (verified)" "$tmp/car.log"
check "--calibrate --vehicle wrote car/installed.toml" test -s "$tmp/car/installed.toml"

rm -f "$dev"
"$bin" simulate --scenario "$tmp/drive.toml" --seed "$seed" --speed 1 --link "$dev" --gnss-link "$tmp/gnss0" \
    --flash "$tmp/flash.bin" --truth "$tmp/truth.csv" >>"$tmp/sim.log" 2>&1 &
pids+=("$!")
wait_for 30 test -e "$tmp/gnss0"
wait_for 30 test -e "$dev"
gnss_dev=$(readlink -f "$tmp/gnss0")
start_run() {
    step "4. compassd run (the drive in real time, its GNSS receiver on a second pty)"
    "$bin" run --config "$cfg" >"$tmp/run.log" 2>&1 &
    run_pid=$!; pids+=("$run_pid")
    check "compassd's NMEA port listens" wait_for 30 bash -c "exec 3<>/dev/tcp/127.0.0.1/$nmea_port"
}
start_gpsd() {
    step "5. gpsd with the GNSS receiver and compassd's NMEA"
    echo "$gpsd_bin -N -n -b -F $tmp/gpsd.sock -S $gpsd_port -P $tmp/gpsd.pid $gnss_dev tcp://127.0.0.1:$nmea_port"
    "$gpsd_bin" -N -n -b -F "$tmp/gpsd.sock" -S "$gpsd_port" -P "$tmp/gpsd.pid" "$gnss_dev" \
        "tcp://127.0.0.1:$nmea_port" >"$tmp/gpsd.log" 2>&1 &
    pids+=("$!")
    check "gpsd listens" wait_for 30 bash -c "exec 3<>/dev/tcp/127.0.0.1/$gpsd_port"
}
if [[ $gpsd_first == 1 ]]; then
    # The wrong order, and its remedy: gpsd first (it drops the tcp:// source it cannot open), then compassd,
    # then the source handed to the running gpsd.
    start_gpsd
    sleep 5
    start_run
    step "5b. gpsdctl add tcp://127.0.0.1:$nmea_port (gpsd was started first)"
    check "gpsdctl add" env GPSD_SOCKET="$tmp/gpsd.sock" "$gpsdctl_bin" add "tcp://127.0.0.1:$nmea_port"
else
    start_run
    start_gpsd
fi

step "6. gpspipe: ATT from compassd, TPV from the receiver (${seconds} s)"
timeout "$seconds" "$gpspipe_bin" -w "127.0.0.1:$gpsd_port" >"$tmp/gpspipe.jsonl" 2>"$tmp/gpspipe.err" || true
"$bin" status --config "$cfg" --json >"$tmp/status.json" 2>"$tmp/status.err" || true
python3 - "$tmp/gpspipe.jsonl" "$tmp/status.json" "$wmm_decl" >"$tmp/summary.txt" <<'EOF' || failed=1
import json, sys
att, tpv, devices = [], [], set()
for raw in open(sys.argv[1], errors="replace"):
    try:
        v = json.loads(raw)
    except ValueError:
        continue
    if v.get("class") == "ATT":
        att.append(v)
    elif v.get("class") == "TPV" and v.get("mode", 0) >= 2:
        tpv.append(v)
    elif v.get("class") == "DEVICES":
        devices |= {d.get("path") for d in v.get("devices", [])}
with_heading = [a for a in att if isinstance(a.get("heading"), (int, float))]
with_pr = [a for a in with_heading if isinstance(a.get("pitch"), (int, float)) and isinstance(a.get("roll"), (int, float))]
print(f"gpsd's devices: {sorted(p for p in devices if p)}")
print(f"ATT: {len(att)}, with heading {len(with_heading)}, with pitch and roll {len(with_pr)}")
print(f"TPV with a fix: {len(tpv)}")
if with_pr:
    a = with_pr[-1]
    print(f"last ATT: heading {a['heading']}°, pitch {a['pitch']}°, roll {a['roll']}°, dip {a.get('dip')}°, mag_st {a.get('mag_st')}")
try:
    s = json.load(open(sys.argv[2]))
    h = s.get("heading") or {}
    print(f"compassd status: heading source {h.get('source')}, attitude_quality {h.get('attitude_quality')}, "
          f"gnss_aided {h.get('gnss_aided')}, heading_sigma_deg {h.get('heading_sigma_deg')}")
except (OSError, ValueError) as e:
    print(f"compassd status: no document ({e})")
ok = len(with_pr) >= 10 and len(tpv) >= 10
sys.exit(0 if ok else 1)
EOF
cat "$tmp/summary.txt"
check "ATT with heading, pitch and roll, and TPV fixes, arrive" grep -q "with pitch and roll [1-9]" "$tmp/summary.txt"
kill -0 "$run_pid" 2>/dev/null && check "compassd run is still running" true || check "compassd run is still running" false
if ((failed)); then
    echo >&2; echo "the recipe FAILED; logs in $tmp (KEEP=1 keeps them):" >&2
    tail -5 "$tmp/run.log" >&2 || true
    exit 1
fi
echo; echo "the recipe ran as written: ATT arrives"
