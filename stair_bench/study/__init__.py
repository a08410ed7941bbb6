"""The study as code: study files, cells, executors, the ledger and the seed-level report."""
