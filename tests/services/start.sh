#!/usr/bin/env bash
# Bring up, as root and from Debian packages only, the real services the tests use:
#   munge; MariaDB + slurmdbd + slurmctld + slurmd (single-node SLURM with accounting);
#   podman's Docker-API service on a unix socket (runc) and a local base image;
#   PostgreSQL for MLflow-on-PostgreSQL tests.
# Idempotent: a service whose pid file names a live process is only re-checked. Each
# service is readiness-checked; one that cannot start ends the script non-zero with a
# message and its log. Writes $STATE/env (KEY=VALUE) for tests/conftest.py.
# Stop everything with tests/services/stop.sh.
set -euo pipefail
# shellcheck source=tests/services/lib.sh
source "$(dirname "${BASH_SOURCE[0]}")/lib.sh"

[[ "$(id -u)" == 0 ]] || die "run as root (daemons, apt-get and podman need it)"

# One start/stop at a time per state folder (several engineers run `make test` at once).
exec 9>"$STATE/.lock"
flock -w 900 9 || die "another start.sh/stop.sh holds $STATE/.lock"

started_at=$SECONDS
mkdir -p "$STATE/log" "$STATE/run"

# ---------------------------------------------------------------- packages
# command-or-file -> Debian package that provides it
declare -A NEEDS=(
    [/usr/sbin/munged]=munge
    [/usr/sbin/mariadbd]=mariadb-server
    [/usr/bin/mariadb]=mariadb-client
    [/usr/sbin/slurmdbd]=slurmdbd
    [/usr/sbin/slurmctld]=slurmctld
    [/usr/sbin/slurmd]=slurmd
    [/usr/bin/sacct]=slurm-client
    [/usr/lib/x86_64-linux-gnu/slurm-wlm/accounting_storage_mysql.so]=slurm-wlm-mysql-plugin
    [/usr/bin/podman]=podman
    [/usr/sbin/runc]=runc
    [/usr/sbin/debootstrap]=debootstrap
    [/usr/bin/pg_isready]=postgresql-client
    [/usr/bin/chromium]=chromium
    [/usr/bin/flock]=util-linux
)
missing=()
for path in "${!NEEDS[@]}"; do
    [[ -e "$path" ]] || missing+=("${NEEDS[$path]}")
done
compgen -G '/usr/lib/postgresql/*/bin/initdb' >/dev/null || missing+=(postgresql)
if ((${#missing[@]})); then
    log "installing Debian packages: ${missing[*]}"
    # Keep package scripts from starting system-wide daemons on their default ports;
    # this script runs its own instances. policy-rc.d is Debian's mechanism for that.
    own_policy=0
    if [[ ! -e /usr/sbin/policy-rc.d ]]; then
        printf '#!/bin/sh\nexit 101\n' >/usr/sbin/policy-rc.d
        chmod 755 /usr/sbin/policy-rc.d
        own_policy=1
    fi
    # With Recommends, as a standard install has them (podman's netavark, catatonit, ...).
    apt_rc=0
    { apt-get update -q && DEBIAN_FRONTEND=noninteractive apt-get install -y -q "${missing[@]}"; } \
        >"$STATE/log/apt.log" 2>&1 || apt_rc=$?
    if ((own_policy)); then rm -f /usr/sbin/policy-rc.d; fi
    ((apt_rc == 0)) || die_log "apt-get install ${missing[*]} failed" "$STATE/log/apt.log"
    log "packages installed after $((SECONDS - started_at)) s"
fi
PGBIN="$(find /usr/lib/postgresql -maxdepth 2 -name bin -type d | sort -V | tail -n 1)"
PASSWORD="$(db_password)"

# ---------------------------------------------------------------- munge
munge_ok() { munge -n | unmunge; }
if ! munge_ok >/dev/null 2>&1; then
    [[ -s /etc/munge/munge.key ]] || mungekey --create --keyfile=/etc/munge/munge.key
    mkdir -p /run/munge
    munged --force </dev/null >"$STATE/log/munged.out" 2>&1 9>&- || die_log "munged did not start" "$STATE/log/munged.out"
    touch "$STATE/run/munge.ours" # stop.sh stops munge only if we started it
    wait_for 20 munge munge_ok || die "munge -n | unmunge does not report Success"
fi

# ---------------------------------------------------------------- MariaDB
DB_DIR="$STATE/mariadb"
DB_SOCK="$DB_DIR/mysqld.sock"
mysql_root() { mariadb --no-defaults --protocol=socket --socket="$DB_SOCK" -u root "$@"; }
if ! pid_alive "$DB_DIR/mysqld.pid"; then
    port_in_use "$MARIADB_PORT" &&
        die "port $MARIADB_PORT is taken by another process (another state folder's MariaDB? set SLAMPERF_MARIADB_PORT)"
    mkdir -p "$DB_DIR"
    if [[ ! -d "$DB_DIR/data/mysql" ]]; then
        log "initialising MariaDB in $DB_DIR/data"
        mariadb-install-db --no-defaults --user=root --datadir="$DB_DIR/data" \
            --auth-root-authentication-method=socket --skip-test-db \
            >"$STATE/log/mariadb-install.log" 2>&1 ||
            die_log "mariadb-install-db failed" "$STATE/log/mariadb-install.log"
    fi
    setsid mariadbd --no-defaults --user=root --datadir="$DB_DIR/data" --socket="$DB_SOCK" \
        --port="$MARIADB_PORT" --bind-address=127.0.0.1 --pid-file="$DB_DIR/mysqld.pid" \
        --log-error="$STATE/log/mariadb.log" --innodb-buffer-pool-size=64M \
        </dev/null >/dev/null 2>&1 9>&- &
    wait_for 60 MariaDB mariadb-admin --no-defaults --socket="$DB_SOCK" -u root ping ||
        die_log "MariaDB did not answer on $DB_SOCK within 60 s" "$STATE/log/mariadb.log"
fi
mysql_root <<SQL || die "could not create the slurmdbd database user in MariaDB"
CREATE DATABASE IF NOT EXISTS slurm_acct_db;
CREATE USER IF NOT EXISTS 'slurm'@'127.0.0.1' IDENTIFIED BY '$PASSWORD';
CREATE USER IF NOT EXISTS 'slurm'@'localhost' IDENTIFIED BY '$PASSWORD';
ALTER USER 'slurm'@'127.0.0.1' IDENTIFIED BY '$PASSWORD';
ALTER USER 'slurm'@'localhost' IDENTIFIED BY '$PASSWORD';
GRANT ALL ON slurm_acct_db.* TO 'slurm'@'127.0.0.1';
GRANT ALL ON slurm_acct_db.* TO 'slurm'@'localhost';
SQL

# ---------------------------------------------------------------- SLURM
mkdir -p "$SLURM_DIR/ctld" "$SLURM_DIR/d"
# The node's real figures from `slurmd -C`; leave ~10 % (at least 1 GiB) of memory to the OS.
read -r CPUS BOARDS SOCKETS CORES THREADS MEM < <(
    slurmd -C | awk '/^NodeName/ {
        for (i = 1; i <= NF; i++) { split($i, kv, "="); v[kv[1]] = kv[2] }
        print v["CPUs"], v["Boards"], v["SocketsPerBoard"], v["CoresPerSocket"], v["ThreadsPerCore"], v["RealMemory"]
    }'
)
[[ -n "${MEM:-}" ]] || die "slurmd -C did not print the node's CPUs/RealMemory"
HEADROOM=$((MEM / 10 > 1024 ? MEM / 10 : 1024))
REAL_MEM=$((MEM - HEADROOM))
DEF_MEM=$((REAL_MEM / CPUS < 1024 ? REAL_MEM / CPUS : 1024))

write_if_changed() { # write_if_changed FILE MODE <content ; returns 0 when FILE changed
    local file="$1" mode="$2" tmp
    tmp="$(mktemp "$file.XXXX")"
    cat >"$tmp"
    chmod "$mode" "$tmp"
    if [[ -f "$file" ]] && cmp -s "$tmp" "$file"; then
        rm -f "$tmp"
        return 1
    fi
    mv "$tmp" "$file"
}

slurm_changed=0
write_if_changed "$SLURM_DIR/slurmdbd.conf" 600 <<EOF && slurm_changed=1
# Written by tests/services/start.sh
AuthType=auth/munge
DbdHost=localhost
SlurmUser=root
LogFile=$STATE/log/slurmdbd.log
PidFile=$STATE/run/slurmdbd.pid
StorageType=accounting_storage/mysql
StorageHost=127.0.0.1
StoragePort=$MARIADB_PORT
StorageUser=slurm
StoragePass=$PASSWORD
StorageLoc=slurm_acct_db
EOF
write_if_changed "$SLURM_CONF" 644 <<EOF && slurm_changed=1
# Written by tests/services/start.sh: single node on localhost, with accounting.
ClusterName=$SLURM_CLUSTER
SlurmctldHost=localhost
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
CredType=cred/munge
MpiDefault=none
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SelectType=select/cons_tres
SelectTypeParameters=CR_Core_Memory
ReturnToService=2
SchedulerType=sched/backfill
MaxArraySize=1001
MaxJobCount=20000
DefMemPerCPU=$DEF_MEM
InactiveLimit=0
KillWait=10
MinJobAge=300
SlurmctldTimeout=30
SlurmdTimeout=60
StateSaveLocation=$SLURM_DIR/ctld
SlurmdSpoolDir=$SLURM_DIR/d
SlurmctldPidFile=$STATE/run/slurmctld.pid
SlurmdPidFile=$STATE/run/slurmd.pid
SlurmctldLogFile=$STATE/log/slurmctld.log
SlurmdLogFile=$STATE/log/slurmd.log
AccountingStorageType=accounting_storage/slurmdbd
AccountingStorageHost=localhost
JobAcctGatherType=jobacct_gather/linux
JobAcctGatherFrequency=30
JobCompType=jobcomp/none
NodeName=localhost NodeAddr=127.0.0.1 CPUs=$CPUS Boards=$BOARDS SocketsPerBoard=$SOCKETS CoresPerSocket=$CORES ThreadsPerCore=$THREADS RealMemory=$REAL_MEM State=UNKNOWN
PartitionName=$SLURM_PARTITION_NAME Nodes=localhost Default=YES MaxTime=INFINITE State=UP
EOF
# Clients find the cluster without SLURM_CONF too, as on a real cluster: the default
# path links to this config unless it is a real file (the machine's own SLURM).
if [[ ! -e /etc/slurm/slurm.conf || -L /etc/slurm/slurm.conf ]]; then
    mkdir -p /etc/slurm
    ln -sfn "$SLURM_CONF" /etc/slurm/slurm.conf
else
    log "/etc/slurm/slurm.conf is the machine's own; shells need SLURM_CONF=$SLURM_CONF"
fi
if ((slurm_changed)); then
    # A changed node or accounting definition needs fresh daemons, not a reconfigure.
    stop_pidfile slurmd "$STATE/run/slurmd.pid"
    stop_pidfile slurmctld "$STATE/run/slurmctld.pid"
    stop_pidfile slurmdbd "$STATE/run/slurmdbd.pid"
fi

sacctmgr_ok() { sacctmgr -n list cluster; }
if ! pid_alive "$STATE/run/slurmdbd.pid"; then
    port_in_use 6819 && die "port 6819 (slurmdbd) is taken: another SLURM accounting daemon runs on this machine; stop it first"
    slurmdbd </dev/null >"$STATE/log/slurmdbd.out" 2>&1 9>&- || die_log "slurmdbd did not start" "$STATE/log/slurmdbd.log"
    wait_for 60 slurmdbd sacctmgr_ok || die_log "slurmdbd does not answer sacctmgr within 60 s" "$STATE/log/slurmdbd.log"
fi
sacctmgr -n -P list cluster format=cluster | grep -qx "$SLURM_CLUSTER" ||
    sacctmgr -i add cluster "$SLURM_CLUSTER" >/dev/null || die "sacctmgr add cluster failed"
sacctmgr -n -P list account format=account | grep -qx slamperf ||
    sacctmgr -i add account slamperf cluster="$SLURM_CLUSTER" >/dev/null || die "sacctmgr add account failed"
# root gets an association with the slamperf account and makes it its default, so jobs
# are accounted to it as a user's jobs are on a real cluster.
sacctmgr -n -P list assoc user=root account=slamperf format=user | grep -qx root ||
    sacctmgr -i add user root account=slamperf cluster="$SLURM_CLUSTER" >/dev/null || die "sacctmgr add user failed"
sacctmgr -n -P list user root format=defaultaccount | grep -qx slamperf ||
    sacctmgr -i modify user root set defaultaccount=slamperf >/dev/null || die "sacctmgr modify user failed"

if ! pid_alive "$STATE/run/slurmctld.pid"; then
    port_in_use 6817 && die "port 6817 (slurmctld) is taken: another slurmctld runs on this machine; stop it first"
    slurmctld -f "$SLURM_CONF" </dev/null >"$STATE/log/slurmctld.out" 2>&1 9>&- ||
        die_log "slurmctld did not start" "$STATE/log/slurmctld.log"
    wait_for 60 slurmctld scontrol ping || die_log "slurmctld does not answer scontrol ping" "$STATE/log/slurmctld.log"
fi
if ! pid_alive "$STATE/run/slurmd.pid"; then
    slurmd -f "$SLURM_CONF" -N localhost </dev/null >"$STATE/log/slurmd.out" 2>&1 9>&- ||
        die_log "slurmd did not start" "$STATE/log/slurmd.log"
fi
# Ready = the node answers and takes jobs (idle, or already busy with someone's jobs);
# a suffix such as * (not responding) or ~ (powered down) is not ready.
node_idle() { [[ "$(sinfo -h -N -n localhost -o '%t')" =~ ^(idle|mix|alloc)$ ]]; }
if ! wait_for 60 "SLURM node localhost (idle)" node_idle; then
    sinfo -N -l >&2 || true
    sinfo -R >&2 || true
    die_log "SLURM node localhost is not idle after 60 s" "$STATE/log/slurmd.log"
fi
sacct_ok() { sacct -n -X -S now; }
wait_for 60 "sacct (accounting)" sacct_ok || die_log "sacct does not answer" "$STATE/log/slurmdbd.log"

# ---------------------------------------------------------------- podman
mkdir -p "$STATE/podman"
cat >"$CONTAINERS_CONF.tmp" <<'EOF'
# Written by tests/services/start.sh. crun and podman's default ulimits fail here with
# "setrlimit RLIMIT_NOFILE: Operation not permitted"; runc with these limits works.
[containers]
default_ulimits = ["nofile=1024:1024", "nproc=4096:4096"]

[engine]
runtime = "runc"
cgroup_manager = "cgroupfs"
events_logger = "file"
EOF
mv "$CONTAINERS_CONF.tmp" "$CONTAINERS_CONF"

docker_ok() {
    local py
    py="$(sdk_python)"
    if [[ -n "$py" ]]; then
        "$py" -c 'import docker, sys; docker.DockerClient(base_url=sys.argv[1]).version()' "unix://$PODMAN_SOCK"
    else # before the venv exists: the same GET /version with the standard library
        python3 - "$PODMAN_SOCK" <<'PY'
import http.client, socket, sys
class C(http.client.HTTPConnection):
    def connect(self):
        self.sock = socket.socket(socket.AF_UNIX); self.sock.connect(sys.argv[1])
c = C("localhost"); c.request("GET", "/version"); sys.exit(c.getresponse().status != 200)
PY
    fi
}
if ! pid_alive "$STATE/run/podman.pid"; then
    rm -f "$PODMAN_SOCK"
    setsid podman system service --time=0 "unix://$PODMAN_SOCK" \
        </dev/null >"$STATE/log/podman.log" 2>&1 9>&- &
    echo $! >"$STATE/run/podman.pid"
fi
wait_for 60 "podman socket (docker API version)" docker_ok ||
    die_log "podman's socket $PODMAN_SOCK does not answer the docker API" "$STATE/log/podman.log"
bash "$(dirname "${BASH_SOURCE[0]}")/base_image.sh"

# ---------------------------------------------------------------- PostgreSQL
PG_DIR="$STATE/postgres"
pg() { runuser -u postgres -- "$@"; }
if ! pg_isready -q -h 127.0.0.1 -p "$POSTGRES_PORT" || [[ ! -f "$PG_DIR/data/postmaster.pid" ]]; then
    port_in_use "$POSTGRES_PORT" &&
        die "port $POSTGRES_PORT is taken by another process (set SLAMPERF_POSTGRES_PORT)"
    mkdir -p "$PG_DIR/run"
    chown postgres:postgres "$PG_DIR" "$PG_DIR/run"
    pg test -x "$PG_DIR" || die "user postgres cannot enter $PG_DIR; put the state folder on a path it can traverse (SLAMPERF_SERVICES_DIR)"
    if [[ ! -f "$PG_DIR/data/PG_VERSION" ]]; then
        log "initialising PostgreSQL in $PG_DIR/data"
        pg "$PGBIN/initdb" -D "$PG_DIR/data" -U postgres -E UTF8 --no-locale \
            --auth-local=peer --auth-host=scram-sha-256 >"$STATE/log/initdb.log" 2>&1 ||
            die_log "initdb failed" "$STATE/log/initdb.log"
    fi
    pg "$PGBIN/pg_ctl" -D "$PG_DIR/data" -l "$PG_DIR/postgres.log" -w -t 60 \
        -o "-c listen_addresses=127.0.0.1 -c port=$POSTGRES_PORT -c unix_socket_directories=$PG_DIR/run" \
        start </dev/null >/dev/null 9>&- || die_log "PostgreSQL did not start" "$PG_DIR/postgres.log"
fi
wait_for 60 "PostgreSQL on 127.0.0.1:$POSTGRES_PORT" pg_isready -h 127.0.0.1 -p "$POSTGRES_PORT" ||
    die_log "pg_isready does not answer on port $POSTGRES_PORT" "$PG_DIR/postgres.log"
psql_pg() { pg psql -X -q -v ON_ERROR_STOP=1 -h "$PG_DIR/run" -p "$POSTGRES_PORT" -U postgres "$@"; }
psql_pg -d postgres >/dev/null <<SQL || die "could not create the PostgreSQL role/database"
SELECT 'CREATE ROLE slamperf LOGIN' WHERE NOT EXISTS (SELECT FROM pg_roles WHERE rolname = 'slamperf')\gexec
ALTER ROLE slamperf LOGIN PASSWORD '$PASSWORD';
SELECT 'CREATE DATABASE mlflow_test OWNER slamperf' WHERE NOT EXISTS (SELECT FROM pg_database WHERE datname = 'mlflow_test')\gexec
SQL

# ---------------------------------------------------------------- env file
cat >"$STATE/env.tmp" <<EOF
# Written by tests/services/start.sh; loaded by tests/conftest.py.
# In a shell: set -a; . $STATE/env; set +a
SLURM_CONF=$SLURM_CONF
SLURM_PARTITION=$SLURM_PARTITION_NAME
DOCKER_HOST=unix://$PODMAN_SOCK
CONTAINERS_CONF=$CONTAINERS_CONF
SLAMPERF_BASE_IMAGE=$BASE_IMAGE
SLAMPERF_TEST_POSTGRES_URI=postgresql+psycopg://slamperf:$PASSWORD@127.0.0.1:$POSTGRES_PORT/mlflow_test
SLAMPERF_TEST_POSTGRES_PORT=$POSTGRES_PORT
EOF
chmod 600 "$STATE/env.tmp"
mv "$STATE/env.tmp" "$STATE/env"
log "all services ready in $((SECONDS - started_at)) s; environment in $STATE/env"
