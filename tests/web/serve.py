"""Run the real server for the web tests in its own process (as deployed: the loop has the GIL
to itself, not shared with Playwright or the test's HTTP client).

    python -m tests.web.serve --port 8000 --viser-port 8080 [--token T]

The app is `server.api.app.create_app` (which includes the dashboard router).
"""

from __future__ import annotations

import argparse

import uvicorn


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--port", type=int, required=True)
    ap.add_argument("--viser-port", type=int, required=True)
    ap.add_argument("--token", default=None)
    ap.add_argument("--data-dir", default="data")
    ap.add_argument("--estop-port", type=int, default=0, help="0: ephemeral; -1: none")
    args = ap.parse_args()

    from server.api.app import create_app
    from server.api.settings import Settings

    settings = Settings(host="127.0.0.1", port=args.port, viser_port=args.viser_port, token=args.token or None,
                        data_dir=args.data_dir, estop_port=None if args.estop_port < 0 else args.estop_port)
    app = create_app(settings)
    uvicorn.run(app, host="127.0.0.1", port=args.port, log_level="warning", lifespan="on")


if __name__ == "__main__":
    main()
