#!/usr/bin/env bash
# Measures the service's latency (frame arrival to line written to the socket) and CPU while a vehicle
# drives, with the attitude estimator on (location.source = "gpsd", the default) and off
# (output.attitude_estimator = false), at 100 Hz.
# (See "Configurations" below.)
#
#   cargo build --release -p compassd
#   tools/measure_service.sh [seconds]        # seconds of measurement per configuration, default 180
#
# What it does, all in a temporary directory, on free loopback ports, nothing left running:
#   1. scenarios/drive.toml copied with device.rate_hz = 100 (the repository's file is not changed);
#   2. a calibration of the installed module from 24 hand-held poses (the drive scenario's module and
#      vehicle with a hand-held motion, `compassd simulate --speed 10 --flash` and `compassd --calibrate`),
#      written to the simulated module's flash, as the end-to-end drive test does with its own calibration;
#   3. per configuration: `compassd simulate` on the drive in real time (seed 7) with its GNSS pty
#      (`--gnss-link`), a real gpsd on that pty, `compassd run` (device.sample_rate_hz = 100, JSON lines on
#      TCP with one client reading them), a warm-up, then `compassd status --json` through the control
#      socket and /proc/PID/stat of `compassd run` at the start and at the end of the window;
#   4. prints the window's histogram percentiles (the service's quarter-octave buckets: a percentile is
#      reported as its bucket's upper bound, "≤"), the CPU of `compassd run` ((utime + stime) / wall time,
#      % of one core) and what the served lines were.
#
# Configurations (CONFIGS, default "estimator plain plain-host"): estimator = the default with gpsd;
# plain = output.attitude_estimator = false, the calibration in the module (drive.toml's module is schema 1
# and the calibration has a temperature model, so the host still corrects every SAMPLE: "source":"host");
# plain-host = without the estimator and the module left uncalibrated, the host applying the state
# directory's calibration.toml. Every line of all three passes the one-sample spike filter (SpikeFilter,
# core/src/stream.rs), which holds each SAMPLE until the next arrives: one sample period, 10 ms at 100 Hz.
# Environment: COMPASSD (the binary; default $CARGO_TARGET_DIR or target, release), WARMUP_S (default 10), SEED (default 7), KEEP=1 keeps the temporary directory.
set -euo pipefail

seconds=${1:-180}
repo=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
bin=${COMPASSD:-${CARGO_TARGET_DIR:-$repo/target}/release/compassd}
configs=${CONFIGS:-estimator plain plain-host}
warmup=${WARMUP_S:-10}
seed=${SEED:-7}
. "$repo/tools/service_lib.sh" measure

# 1. The scenario at 100 Hz, and its hand-held twin for the calibration.
python3 - "$repo/scenarios/drive.toml" "$tmp/drive100.toml" "$tmp/handheld100.toml" <<'EOF'
import re, sys
src, drive, hand = sys.argv[1:]
text = open(src).read()
text, n = re.subn(r"(?m)^rate_hz = \d+", "rate_hz = 100", text, count=1)
assert n == 1, "no device rate_hz in drive.toml"
open(drive, "w").write("# scenarios/drive.toml at 100 Hz (tools/measure_service.sh)\n" + text)
head = text[: text.index("\n[travel]")]
open(hand, "w").write(head + '\n\n[motion]\nkind = "hand_held"\nposes = 24\n')
EOF
field_ut=$(sed -n 's/^field_ut = \([0-9.]*\).*/\1/p' "$tmp/drive100.toml")

mkdir -p "$tmp/state"
cat >"$tmp/calibrate.toml" <<EOF
[device]
sample_rate_hz = 100
[service]
state_dir = "$tmp/state"
EOF

# 2. The calibration, written to the simulated module's flash.
echo "calibrating the installed module from hand-held poses (simulator at 10x) ..." >&2
"$bin" simulate --scenario "$tmp/handheld100.toml" --seed "$seed" --speed 10 --link "$tmp/c0" \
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

ticks=$(getconf CLK_TCK)
cpu_ticks() { # utime + stime of a process, clock ticks (fields 14 and 15, after the command name)
    local s
    s=$(<"/proc/$1/stat")
    s=${s##*) }
    set -- $s
    echo $(( ${12} + ${13} ))
}
now_ns() { date +%s%N; }

# 3. One configuration.
measure() {
    local name=$1 estimator=true
    [[ $name == plain* ]] && estimator=false
    local d=$tmp/$name
    mkdir -p "$d"
    # plain-host: a module with no calibration of its own, so the host applies the state directory's
    # calibration.toml to every SAMPLE (the path the estimator's lines take, spike filter included).
    [[ $name == plain-host ]] || cp "$tmp/flash.bin" "$d/flash.bin"
    cp -r "$tmp/state" "$d/state"
    local gpsd_port json_port nmea_port
    gpsd_port=$(free_port); json_port=$(free_port); nmea_port=$(free_port)

    "$bin" simulate --scenario "$tmp/drive100.toml" --seed "$seed" --speed 1 --link "$d/compass0" \
        --gnss-link "$d/gnss0" --flash "$d/flash.bin" --truth "$d/truth.csv" >"$d/sim.log" 2>&1 &
    local sim=$!; pids+=("$sim")
    wait_for 30 test -e "$d/gnss0"
    wait_for 30 test -e "$d/compass0"
    "$gpsd_bin" -N -n -b -S "$gpsd_port" -P "$d/gpsd.pid" "$(readlink -f "$d/gnss0")" \
        >"$d/gpsd.log" 2>&1 &
    local gpsd=$!; pids+=("$gpsd")

    cat >"$d/run.toml" <<EOF
[device]
port = "$d/compass0"
sample_rate_hz = 100
[location]
field_ut = $field_ut
source = "gpsd"
gpsd = "127.0.0.1:$gpsd_port"
[output]
nmea_tcp = "127.0.0.1:$nmea_port"
json_tcp = "127.0.0.1:$json_port"
attitude_estimator = $estimator
[service]
state_dir = "$d/state"
control_socket = "$d/control.sock"
EOF
    "$bin" run --config "$d/run.toml" >"$d/run.log" 2>&1 &
    local run=$!; pids+=("$run")
    # One client reading the JSON lines (the latency is taken when a line is written to a client's socket).
    wait_for 30 bash -c "exec 3<>/dev/tcp/127.0.0.1/$json_port"
    bash -c "exec cat </dev/tcp/127.0.0.1/$json_port" >"$d/lines.jsonl" &
    local client=$!; pids+=("$client")
    status() { "$bin" status --socket "$d/control.sock" --json; }
    if ! wait_for 60 bash -c "[[ -s '$d/lines.jsonl' ]]"; then
        tail -20 "$d/run.log" >&2
        echo "$name: no JSON line served within 60 s" >&2
        exit 1
    fi
    sleep "$warmup"

    local t0 c0 b0 t1 c1 b1
    status >"$d/status0.json"
    t0=$(now_ns); c0=$(cpu_ticks "$run"); b0=$(stat -c %s "$d/lines.jsonl")
    sleep "$seconds"
    status >"$d/status1.json"
    t1=$(now_ns); c1=$(cpu_ticks "$run"); b1=$(stat -c %s "$d/lines.jsonl")
    stop "$client" "$run" "$gpsd" "$sim"

    python3 - "$name" "$d" "$t0" "$t1" "$c0" "$c1" "$ticks" "$b0" "$b1" <<'EOF'
import collections, json, math, sys
name, d = sys.argv[1], sys.argv[2]
t0, t1, c0, c1, ticks, b0, b1 = map(int, sys.argv[3:])
s0, s1 = (json.load(open(f"{d}/status{i}.json")) for i in (0, 1))
def hist(s):
    return {b["le_us"]: b["count"] for b in s["latency_us"]["histogram"]}
h0, h1 = hist(s0), hist(s1)
window = sorted((le, h1[le] - h0.get(le, 0)) for le in h1 if h1[le] - h0.get(le, 0) > 0)
n = sum(c for _, c in window)
def pct(q):
    target, acc = max(1, math.ceil(q * n)), 0
    for le, c in window:
        acc += c
        if acc >= target:
            return le
wall = (t1 - t0) / 1e9
cpu = (c1 - c0) / ticks
with open(f"{d}/lines.jsonl", "rb") as f:
    f.seek(b0)
    raw = f.read(b1 - b0).decode(errors="replace").splitlines()
lines = []
for r in raw:
    try:
        lines.append(json.loads(r))
    except ValueError:
        pass  # the window cuts the first and the last line
kinds = collections.Counter(
    (l.get("source"), l.get("attitude_quality") or "-") for l in lines)
aided = sum(1 for l in lines if l.get("gnss_aided"))
ts = [l["t"] for l in lines if isinstance(l.get("t"), (int, float))]
moving = total = 0
if ts:
    lo, hi = min(ts), max(ts)
    with open(f"{d}/truth.csv") as f:
        head = f.readline().strip().split(",")
        it, im = head.index("t"), head.index("moving")
        for row in f:
            v = row.split(",")
            t = float(v[it])
            if lo <= t <= hi:
                total += 1
                moving += v[im].strip() == "1"
rate = total / (max(ts) - min(ts)) if ts and max(ts) > min(ts) else 0
print(f"== {name}: output.attitude_estimator = {'false' if name.startswith('plain') else 'true'}, "
      f"location.source = gpsd, calibration {'in the state directory (host)' if name == 'plain-host' else 'in the module'}")
print(f"window {wall:.1f} s wall; device time {min(ts):.1f}-{max(ts):.1f} s, "
      f"{moving / max(rate, 1):.1f} s of it moving ({moving} of {total} samples at {rate:.0f} Hz)")
print(f"lines served in the window: {len(lines)} JSON ({len(lines) / wall:.1f}/s), {aided} GNSS-aided; "
      "by source/attitude_quality: "
      + ", ".join(f"{s}/{q} {c}" for (s, q), c in sorted(kinds.items(), key=lambda kv: -kv[1])))
print(f"latency (frame arrival to line written, quarter-octave buckets, upper bounds): "
      f"p50 <= {pct(0.5)} us, p99 <= {pct(0.99)} us over {n} lines; "
      f"max since start {s1['latency_us']['max']} us")
print("histogram (le_us:count): " + " ".join(f"{le}:{c}" for le, c in window))
print(f"CPU of compassd run: {cpu:.2f} s (utime+stime) over {wall:.1f} s = {100 * cpu / wall:.3f} % of one core")
EOF
}

echo "measuring ${seconds} s per configuration after ${warmup} s of warm-up: $configs" >&2
for c in $configs; do
    measure "$c"
done
