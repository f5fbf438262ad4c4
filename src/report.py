"""`python src/report.py <multirun dir> [<multirun dir> ...] [--out DIR] [--wandb]`: collect sweeps into the
paper's tables (markdown + CSV) and plots. All logic lives in sldstar.pipelines.report."""

from sldstar.pipelines.report import main

if __name__ == "__main__":
    main()
