"""MLflow tracking: store creation, run logging, serving, merging and the paper's figures.

Importing this package makes MLflow offline before ``mlflow`` itself is imported anywhere in
the process (compute nodes have no network; the telemetry thread once broke a request here),
see :mod:`slamperf.tracking.offline`.
"""

from slamperf.tracking.offline import make_offline

make_offline()
