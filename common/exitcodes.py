"""Process exit codes shared by dvla-server, dvla-client and decent-vla."""

OK = 0  # the experiment completed
FAILURE = 1  # an unexpected runtime failure
USAGE = 2  # bad command line or config file
INTERRUPTED = 3  # stopped by a signal before the experiment completed
REFUSED = 4  # the site was refused by the server (manifest, weights, version, auth)
UNREACHABLE = 5  # the server could not be reached within the retry budget
# A round checkpoint could not be written, or the state directory's disk is full
# (common/diskfull.py; both daemons); what is on disk is intact. Not restarted by systemd.
CHECKPOINT_FAILED = 6
