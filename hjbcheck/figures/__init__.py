"""Figures: per run, per study and of training curves, and the inputs they read (run files,
audit and study directories). The colours and canvas they share are hjbcheck.support.plotting;
the audit draws its own figures (hjbcheck.audit.figures), which these reuse."""
