# Shared helpers for tests/services/{start,stop,base_image}.sh (sourced, not run).
#
# Everything lives under one state folder so a checkout's services never touch
# another checkout's files: $STATE (default <repo>/.services, override with
# SLAMPERF_SERVICES_DIR). Daemons write their pid files there; a service counts as
# "ours and running" when its pid file names a live process.

REPO_ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
STATE="${SLAMPERF_SERVICES_DIR:-$REPO_ROOT/.services}"
mkdir -p "$STATE"
STATE="$(cd "$STATE" && pwd)"

# Fixed ports on 127.0.0.1; overridable so two state folders can coexist where the
# service allows it (SLURM's daemons are one per machine whatever we do).
MARIADB_PORT="${SLAMPERF_MARIADB_PORT:-53306}"
POSTGRES_PORT="${SLAMPERF_POSTGRES_PORT:-55432}"
SLURM_PARTITION_NAME="${SLAMPERF_SLURM_PARTITION:-debug}"
SLURM_CLUSTER="slamperf"
BASE_IMAGE="localhost/slamperf-base:bookworm"

SLURM_DIR="$STATE/slurm"
export SLURM_CONF="$SLURM_DIR/slurm.conf"
export CONTAINERS_CONF="$STATE/podman/containers.conf"
PODMAN_SOCK="$STATE/podman/podman.sock"

log() { printf '[services] %s\n' "$*" >&2; }

die() {
    printf '[services] ERROR: %s\n' "$*" >&2
    exit 1
}

# die with the last lines of a log file, so CI output says why a daemon did not come up.
die_log() {
    local msg="$1" file="$2"
    if [[ -f "$file" ]]; then
        printf '[services] --- last lines of %s ---\n' "$file" >&2
        tail -n 25 "$file" >&2
    fi
    die "$msg (log: $file)"
}

pid_alive() {
    local file="$1" pid
    [[ -f "$file" ]] || return 1
    pid="$(tr -dc '0-9' <"$file")"
    [[ -n "$pid" ]] && kill -0 "$pid" 2>/dev/null
}

# wait_for SECONDS DESCRIPTION CMD... : poll CMD every 0.5 s until it succeeds.
wait_for() {
    local seconds="$1" what="$2"
    shift 2
    local deadline=$((SECONDS + seconds))
    until "$@" >/dev/null 2>&1; do
        if ((SECONDS >= deadline)); then
            return 1
        fi
        sleep 0.5
    done
    log "$what ready"
}

# stop_pidfile NAME FILE: SIGTERM the process and wait up to 30 s for it to exit.
stop_pidfile() {
    local name="$1" file="$2" pid
    if ! pid_alive "$file"; then
        rm -f "$file"
        return 0
    fi
    pid="$(tr -dc '0-9' <"$file")"
    log "stopping $name (pid $pid)"
    kill -TERM "$pid" 2>/dev/null || true
    local deadline=$((SECONDS + 30))
    while kill -0 "$pid" 2>/dev/null; do
        if ((SECONDS >= deadline)); then
            log "$name did not stop in 30 s; sending SIGKILL"
            kill -KILL "$pid" 2>/dev/null || true
            break
        fi
        sleep 0.2
    done
    rm -f "$file"
    log "$name stopped after $((SECONDS + 30 - deadline)) s"
}

# True when something accepts TCP connections on 127.0.0.1:PORT (bash's /dev/tcp, no tools).
port_in_use() {
    (exec 3<>"/dev/tcp/127.0.0.1/$1") 2>/dev/null
}

# A random password made once per state folder (mode 600); used for MariaDB and PostgreSQL.
db_password() {
    local file="$STATE/db.password"
    if [[ ! -s "$file" ]]; then
        (umask 077 && od -An -N12 -tx1 /dev/urandom | tr -d ' \n' >"$file")
    fi
    cat "$file"
}

# The Python used for the docker-SDK readiness check: the project's venv when it has the
# SDK, else none (the check then speaks HTTP to the socket with the system python3).
sdk_python() {
    local py="$REPO_ROOT/.venv/bin/python"
    if [[ -x "$py" ]] && "$py" -c 'import docker' 2>/dev/null; then
        echo "$py"
    fi
}
