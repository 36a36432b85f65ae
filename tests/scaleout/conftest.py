import os
import secrets

os.environ["RAY_USAGE_STATS_ENABLED"] = "0"
# Ray 2.5x starts clusters with token authentication on: `ray start --head` refuses to run
# without a token (a fresh machine has no ~/.ray/auth_token), and every client must present the
# same one. The test cluster and its clients (this process and the CLI subprocesses, which
# inherit the environment) share one throwaway token; a user's ~/.ray is never touched.
os.environ.setdefault("RAY_AUTH_TOKEN", secrets.token_hex(32))
