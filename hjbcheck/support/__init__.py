"""Plumbing every layer uses and none depends on beyond it: files, signals, locks, progress, threads, config, errors."""
