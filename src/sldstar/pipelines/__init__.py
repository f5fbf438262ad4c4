"""What the entry scripts in src/ call: prepare.run, train.run, localize.run, report.run."""
