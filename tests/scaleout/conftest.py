import os

# Ray resolves 127.0.0.1 to the machine's outward address unless told it runs single-host; keep
# every test cluster on loopback. Must be set before ray is imported (read at import time).
os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"
os.environ["RAY_USAGE_STATS_ENABLED"] = "0"
