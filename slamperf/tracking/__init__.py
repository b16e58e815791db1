"""MLflow tracking: store creation, run logging, serving, merging and the paper's figures.

Importing this package makes MLflow offline before ``mlflow`` itself is imported anywhere in
the process (compute nodes have no network; the telemetry thread once broke a request here),
see :mod:`slamperf.tracking.offline`.
"""

import logging

from slamperf.tracking.offline import make_offline

make_offline()

# MLflow logs a failed database query with its whole SQLAlchemy traceback (76 lines) and then
# raises it; slamperf's CLI reports the raised error in one line, so the log only repeats it.
logging.getLogger("mlflow.store.db.utils").setLevel(logging.CRITICAL)
