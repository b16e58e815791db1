#!/usr/bin/env bash
# Stop what tests/services/start.sh started from this state folder, in reverse order.
# Keeps the data (MariaDB/PostgreSQL datadirs, SLURM state, base-image tarball) so the
# next start is quick; `rm -rf .services` after this forgets everything. munge is
# stopped only when start.sh started it (it may be the machine's own service).
set -euo pipefail
# shellcheck source=tests/services/lib.sh
source "$(dirname "${BASH_SOURCE[0]}")/lib.sh"

[[ "$(id -u)" == 0 ]] || die "run as root"
exec 9>"$STATE/.lock"
flock -w 900 9 || die "another start.sh/stop.sh holds $STATE/.lock"
started_at=$SECONDS

PG_DATA="$STATE/postgres/data"
if [[ -f "$PG_DATA/postmaster.pid" ]]; then
    PGBIN="$(find /usr/lib/postgresql -maxdepth 2 -name bin -type d | sort -V | tail -n 1)"
    log "stopping PostgreSQL"
    runuser -u postgres -- "$PGBIN/pg_ctl" -D "$PG_DATA" -m fast -w -t 60 stop >/dev/null ||
        log "pg_ctl stop failed (see $STATE/postgres/postgres.log)"
fi

stop_pidfile "podman service" "$STATE/run/podman.pid"
rm -f "$STATE/podman/podman.sock"

stop_pidfile slurmd "$STATE/run/slurmd.pid"
stop_pidfile slurmctld "$STATE/run/slurmctld.pid"
stop_pidfile slurmdbd "$STATE/run/slurmdbd.pid"
stop_pidfile MariaDB "$STATE/mariadb/mysqld.pid"

if [[ -f "$STATE/run/munge.ours" ]]; then
    stop_pidfile munged /run/munge/munged.pid
    rm -f "$STATE/run/munge.ours"
fi

if [[ "$(readlink /etc/slurm/slurm.conf 2>/dev/null)" == "$SLURM_CONF" ]]; then
    rm -f /etc/slurm/slurm.conf
fi
rm -f "$STATE/env"
log "all services stopped in $((SECONDS - started_at)) s"
