# MLflow tracking in a local SQLite file, no account or network:
# `mlflow ui --backend-store-uri sqlite:///data/mlflow/mlflow.db` (docs/dashboards.md).
kind: mlflow
save_dir: ${paths.data_dir}/mlflow   # mlflow.db (runs, parameters, metrics) and artifacts/
tracking_uri: null  # null: sqlite:///<save_dir>/mlflow.db; or a tracking server, e.g. http://127.0.0.1:5000
experiment: null    # null: the sweep (in a multirun) or the ensemble; one experiment compares its runs
