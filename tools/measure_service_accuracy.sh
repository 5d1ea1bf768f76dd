#!/usr/bin/env bash
# Measures the SERVICE's heading accuracy while a vehicle drives, over a long drive, scored like the offline
# pipeline (`compassd apply --gnss` + `compassd score`), and beside it the offline pipeline on the same drive.
#
#   cargo build --release -p compassd
#   tools/measure_service_accuracy.sh [seconds]     # seconds of served lines, default 300
#   RATE=100 tools/measure_service_accuracy.sh      # the drive at 100 Hz instead of drive.toml's 50 Hz
#
# What it does, all in a temporary directory, on free loopback ports, nothing left running:
#   1. scenarios/drive.toml copied with device.rate_hz = RATE (default 50, drive.toml's own rate; the
#      repository's file is not changed) and its hand-held twin;
#   2. the installed module calibrated from 24 hand-held poses (`compassd simulate --speed 10 --flash`,
#      `compassd --calibrate`), as tools/measure_service.sh and the end-to-end drive test do;
#   3. the service: `compassd simulate` on the drive in real time (seed SEED) with `--truth` and its GNSS pty,
#      a real gpsd on that pty, `compassd run` (location.source = "gpsd", the attitude estimator on, the
#      default; the calibration in the module's flash) and one JSON lines client that keeps every line;
#   4. with OFFLINE=1 (the default), at the same time, a twin: a second `compassd simulate` of the same
#      scenario and seed (the same drive: its truth is checked against the first's), its own gpsd, and
#      `compassd record` (location.source = "gpsd": the raw CSV and the GNSS CSV beside it), the module left
#      uncalibrated; then `compassd apply --calibration <the same calibration.toml> --gnss` on it;
#   5. the served lines written as an applied-format CSV (t, heading_deg, heading_sigma_deg, and
#      attitude_quality, gnss_aided, source), sorted by t, and both it and the offline output cut to the same
#      window of device time: from SKIP_S (default 5) after the later of the two first lines to the earlier of
#      the two last lines; then `compassd score --heading ... --truth ...` on each (one scorer for both: a
#      line is paired with the truth row at its device time, within 1 ms; `moving` from the truth);
#   6. prints the two scores (and the offline one again on only the samples the service served: its
#      one-sample spike filter drops some SAMPLEs while driving, `record` keeps every one), the count of lines, the GNSS-aided share of the moving lines and the
#      attitude_quality counts.
#
# Clock: the served JSON `t` and the recorded `t` are the module's device time, the truth's clock, so the
# scoring needs no clock mapping. (Inside the service and `record` alike, gpsd's UTC fixes are put on the
# device clock by the host's clock; that is part of what is measured.)
# Environment: COMPASSD (the binary; default $CARGO_TARGET_DIR or target, release), RATE (default 50),
# SEED (default 7), SKIP_S (default 5), OFFLINE (default 1), KEEP=1 keeps the temporary directory.
set -euo pipefail

seconds=${1:-300}
repo=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
bin=${COMPASSD:-${CARGO_TARGET_DIR:-$repo/target}/release/compassd}
rate=${RATE:-50}
seed=${SEED:-7}
skip=${SKIP_S:-5}
offline=${OFFLINE:-1}
. "$repo/tools/service_lib.sh" accuracy

# 1. The scenario at RATE, and its hand-held twin for the calibration.
python3 - "$repo/scenarios/drive.toml" "$tmp/drive.toml" "$tmp/handheld.toml" "$rate" <<'EOF'
import re, sys
src, drive, hand, rate = sys.argv[1:]
text = open(src).read()
text, n = re.subn(r"(?m)^rate_hz = \d+", f"rate_hz = {rate}", text, count=1)
assert n == 1, "no device rate_hz in drive.toml"
open(drive, "w").write(f"# scenarios/drive.toml at {rate} Hz (tools/measure_service_accuracy.sh)\n" + text)
head = text[: text.index("\n[travel]")]
open(hand, "w").write(head + '\n\n[motion]\nkind = "hand_held"\nposes = 24\n')
EOF
field_ut=$(sed -n 's/^field_ut = \([0-9.]*\).*/\1/p' "$tmp/drive.toml")

mkdir -p "$tmp/state"
cat >"$tmp/calibrate.toml" <<EOF
[device]
sample_rate_hz = $rate
[service]
state_dir = "$tmp/state"
EOF

# 2. The calibration, written to the simulated module's flash (and to $tmp/state/calibration.toml).
echo "calibrating the installed module from hand-held poses (simulator at 10x) ..." >&2
"$bin" simulate --scenario "$tmp/handheld.toml" --seed "$seed" --speed 10 --link "$tmp/c0" \
    --flash "$tmp/flash.bin" >"$tmp/sim-cal.log" 2>&1 &
sim=$!; pids+=("$sim")
wait_for 30 test -e "$tmp/c0"
if ! "$bin" --calibrate --port "$tmp/c0" --field-ut "$field_ut" --config "$tmp/calibrate.toml" \
    --output-dir "$tmp/bench" >"$tmp/calibrate.log" 2>&1; then
    tail -20 "$tmp/calibrate.log" >&2
    echo "the calibration failed" >&2
    exit 1
fi
stop "$sim"
grep -m1 "in force" "$tmp/calibrate.log" >&2 || true
[[ -s $tmp/state/calibration.toml ]] || { echo "no $tmp/state/calibration.toml" >&2; exit 1; }

# Starts `compassd simulate` on the drive and a gpsd on its GNSS pty in directory $1; sets sim_pid, gpsd_port.
start_drive() {
    local d=$1
    "$bin" simulate --scenario "$tmp/drive.toml" --seed "$seed" --speed 1 --link "$d/compass0" \
        --gnss-link "$d/gnss0" --flash "$d/flash.bin" --truth "$d/truth.csv" >"$d/sim.log" 2>&1 &
    sim_pid=$!; pids+=("$sim_pid")
    wait_for 30 test -e "$d/gnss0"
    wait_for 30 test -e "$d/compass0"
    gpsd_port=$(free_port)
    "$gpsd_bin" -N -n -b -S "$gpsd_port" -P "$d/gpsd.pid" "$(readlink -f "$d/gnss0")" \
        >"$d/gpsd.log" 2>&1 &
    pids+=("$!")
}

# 3. The service.
s=$tmp/service
mkdir -p "$s"
cp "$tmp/flash.bin" "$s/flash.bin"
cp -r "$tmp/state" "$s/state"
start_drive "$s"
s_sim=$sim_pid
json_port=$(free_port); nmea_port=$(free_port)
cat >"$s/run.toml" <<EOF
[device]
port = "$s/compass0"
sample_rate_hz = $rate
[location]
field_ut = $field_ut
source = "gpsd"
gpsd = "127.0.0.1:$gpsd_port"
[output]
nmea_tcp = "127.0.0.1:$nmea_port"
json_tcp = "127.0.0.1:$json_port"
[service]
state_dir = "$s/state"
control_socket = "$s/control.sock"
EOF
"$bin" run --config "$s/run.toml" >"$s/run.log" 2>&1 &
pids+=("$!")

# 4. The offline twin: the same drive recorded raw with its GNSS.
o=$tmp/offline
if [[ $offline == 1 ]]; then
    mkdir -p "$o"
    start_drive "$o"
    cat >"$o/record.toml" <<EOF
[device]
port = "$o/compass0"
sample_rate_hz = $rate
[location]
field_ut = $field_ut
source = "gpsd"
gpsd = "127.0.0.1:$gpsd_port"
[service]
state_dir = "$o/state"
EOF
    "$bin" record --config "$o/record.toml" --output "$o/raw.csv" --gnss-output "$o/gnss.csv" \
        >"$o/record.log" 2>&1 &
    rec=$!; pids+=("$rec")
fi

# One client keeping every JSON line.
wait_for 30 bash -c "exec 3<>/dev/tcp/127.0.0.1/$json_port"
bash -c "exec cat </dev/tcp/127.0.0.1/$json_port" >"$s/lines.jsonl" &
pids+=("$!")
if ! wait_for 60 bash -c "[[ -s '$s/lines.jsonl' ]]"; then
    tail -20 "$s/run.log" >&2
    echo "no JSON line served within 60 s" >&2
    exit 1
fi
echo "recording ${seconds} s of served lines at ${rate} Hz (seed $seed)$([[ $offline == 1 ]] && echo ', and the offline twin') ..." >&2
sleep "$seconds"
if [[ $offline == 1 ]]; then
    kill -TERM "$rec" 2>/dev/null || true  # record finishes its two files on SIGTERM
    wait "$rec" 2>/dev/null || true
fi
stop "${pids[@]}"

# 5. and 6. Applied-format CSVs over one window, scored by `compassd score`.
if [[ $offline == 1 ]]; then
    if ! "$bin" apply --calibration "$tmp/state/calibration.toml" --input "$o/raw.csv" --gnss "$o/gnss.csv" \
        --output "$o/applied.csv" >"$o/apply.log" 2>&1; then
        cat "$o/apply.log" >&2
        echo "compassd apply failed" >&2
        exit 1
    fi
fi
python3 - "$s" "$o" "$offline" "$skip" "$rate" <<'EOF'
import csv, collections, json, sys
s, o, offline, skip, rate = sys.argv[1], sys.argv[2], sys.argv[3] == "1", float(sys.argv[4]), sys.argv[5]
lines = []
with open(f"{s}/lines.jsonl", "rb") as f:
    for raw in f.read().decode(errors="replace").splitlines():
        try:
            v = json.loads(raw)
        except ValueError:
            continue  # a cut last line
        if isinstance(v.get("t"), (int, float)):
            lines.append(v)
lines.sort(key=lambda v: v["t"])  # stable: lines of one time keep their order
lo, hi = lines[0]["t"], lines[-1]["t"]
applied = []
if offline:
    with open(f"{o}/applied.csv") as f:
        applied = list(csv.DictReader(f))
    lo = max(lo, float(applied[0]["t"]))
    hi = min(hi, float(applied[-1]["t"]))
    # The twin is the same drive: its truth agrees with the service's over the window.
    def truth_rows(p):
        with open(p) as f:
            return {round(float(r["t"]), 3): r for r in csv.DictReader(f)}
    ts, to = truth_rows(f"{s}/truth.csv"), truth_rows(f"{o}/truth.csv")
    common = [k for k in ts if lo <= k <= hi and k in to]
    worst = max(abs(float(ts[k]["heading_deg"]) - float(to[k]["heading_deg"])) for k in common)
    print(f"the twin's truth against the service's: {len(common)} common rows in the window, "
          f"largest heading difference {worst:.6f}°")
    assert worst < 1e-3, "the offline twin is not the same drive"
lo += skip
def write(path, rows):
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["t", "heading_deg", "heading_sigma_deg", "attitude_quality", "gnss_aided", "source"])
        for r in rows:
            w.writerow(r)
def cell(x):
    return "" if x is None else x
served = [(f"{v['t']:.6f}", cell(v.get("heading_deg")), cell(v.get("heading_sigma_deg")),
           cell(v.get("attitude_quality")), int(bool(v.get("gnss_aided"))), cell(v.get("source")))
          for v in lines if lo <= v["t"] <= hi]
write(f"{s}/served.csv", served)
if offline:
    window = [(r["t"], r["heading_deg"], r["heading_sigma_deg"], r.get("attitude_quality", ""),
               r.get("gnss_aided", ""), "apply") for r in applied if lo <= float(r["t"]) <= hi]
    write(f"{o}/applied-window.csv", window)
    # Only the samples the service served too (its spike filter drops some SAMPLEs; record keeps them all).
    at = {round(float(r[0]), 3) for r in served}
    write(f"{o}/applied-served-times.csv", [r for r in window if round(float(r[0]), 3) in at])
with open(f"{s}/truth.csv") as f:
    moving = {round(float(r["t"]), 3): r["moving"] == "1" for r in csv.DictReader(f)}
mv = [r for r in served if moving.get(round(float(r[0]), 3))]
aided = sum(1 for r in mv if r[4] == 1)
n_moving_truth = sum(1 for k, m in moving.items() if m and lo <= k <= hi)
print(f"window: device time {lo:.2f}-{hi:.2f} s ({hi - lo:.1f} s; the {skip:g} s after the later first line "
      f"left out), {n_moving_truth / float(rate):.1f} s of it moving")
print(f"served lines in the window: {len(served)} ({len(served) / max(hi - lo, 1e-9):.1f}/s), "
      f"{len(mv)} at a moving truth row, {aided} of those GNSS-aided ({100 * aided / max(len(mv), 1):.1f} %)")
q = collections.Counter((r[5], r[3] or "-") for r in served)
print("by source/attitude_quality: " + ", ".join(f"{a}/{b} {c}" for (a, b), c in q.most_common()))
EOF
echo "== the service (served JSON lines, $s/served.csv):"
"$bin" score --heading "$s/served.csv" --truth "$s/truth.csv"
if [[ $offline == 1 ]]; then
    echo "== offline on the twin (compassd record + apply --gnss, the same window):"
    "$bin" score --heading "$o/applied-window.csv" --truth "$o/truth.csv"
    echo "== offline on the twin, only at the device times the service served:"
    "$bin" score --heading "$o/applied-served-times.csv" --truth "$o/truth.csv"
fi
