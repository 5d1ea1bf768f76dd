# Shared by tools/measure_service.sh and tools/measure_service_accuracy.sh (sourced, not run): finds gpsd,
# checks what the measurement needs, makes the temporary directory /tmp/compassd-NAME.XXXXXX ($tmp) and the
# helpers that start and stop what the script runs (pids, cleanup on exit, stop, free_port, wait_for).
# The caller sets $bin (the compassd binary) first.
gpsd_bin=$(command -v gpsd || true)
for g in /usr/sbin/gpsd /usr/bin/gpsd /usr/local/sbin/gpsd; do
    [[ -z $gpsd_bin && -x $g ]] && gpsd_bin=$g
done
[[ -x $bin ]] || { echo "no $bin: cargo build --release -p compassd (or COMPASSD=...)" >&2; exit 1; }
[[ -n $gpsd_bin ]] || { echo "gpsd is not installed (apt-get install gpsd)" >&2; exit 1; }
command -v python3 >/dev/null || { echo "python3 is needed" >&2; exit 1; }

tmp=$(mktemp -d "/tmp/compassd-${1:-measure}.XXXXXX")
pids=()
cleanup() {
    local p
    for p in "${pids[@]}"; do
        kill "$p" 2>/dev/null || true
    done
    for p in "${pids[@]}"; do
        wait "$p" 2>/dev/null || true
    done
    pids=()
    if [[ ${KEEP:-0} == 1 ]]; then echo "kept $tmp" >&2; else rm -rf "$tmp"; fi
}
trap cleanup EXIT
# Stops the given pids (each started by this script) and forgets them.
stop() {
    local p q keep=()
    for p in "$@"; do kill "$p" 2>/dev/null || true; done
    for p in "$@"; do wait "$p" 2>/dev/null || true; done
    for q in "${pids[@]}"; do
        [[ " $* " == *" $q "* ]] || keep+=("$q")
    done
    pids=("${keep[@]}")
}
free_port() {
    python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])'
}
wait_for() { # wait_for SECONDS COMMAND...
    local deadline=$((SECONDS + $1)); shift
    until "$@" >/dev/null 2>&1; do
        ((SECONDS < deadline)) || return 1
        sleep 0.2
    done
}
