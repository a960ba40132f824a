# Scheduled retraining: rebuild what changed, gate on unseen-category metrics, share the cache.
name: retrain
on:
  schedule:
    - cron: "17 3 * * 1"   # Mondays 03:17 UTC
  workflow_dispatch: {}

jobs:
  retrain:
    runs-on: ubuntu-latest
    timeout-minutes: 120
    env:
      # A DVC remote from repository secrets, e.g. s3://bucket/sacpose (needs the dvc-s3 extra).
      DVC_REMOTE_URL: ${{ secrets.DVC_REMOTE_URL }}
      AWS_ACCESS_KEY_ID: ${{ secrets.AWS_ACCESS_KEY_ID }}
      AWS_SECRET_ACCESS_KEY: ${{ secrets.AWS_SECRET_ACCESS_KEY }}
    steps:
      - uses: actions/checkout@v4
        with:
          fetch-depth: 0   # `dvc metrics diff` compares against the default branch
      - uses: actions/setup-python@v5
        with:
          python-version: "3.11"
      - name: Set up (the README's command, without running the pipeline yet)
        run: sudo make setup
      - name: Configure the remote
        run: |
          if [ -n "$DVC_REMOTE_URL" ]; then
            .venv/bin/pip install -q -c constraints.txt "dvc-s3"
            .venv/bin/dvc remote add -d -f ci "$DVC_REMOTE_URL"
          else
            echo "::notice::DVC_REMOTE_URL is not set: no shared cache, everything is rebuilt"
          fi
      - name: Pull the run cache
        if: env.DVC_REMOTE_URL != ''
        run: .venv/bin/dvc pull --run-cache --allow-missing || echo "::notice::nothing to pull yet"
      - name: Reproduce
        run: PATH="$PWD/.venv/bin:$PATH" dvc repro
      - name: Push the run cache
        if: env.DVC_REMOTE_URL != ''
        run: .venv/bin/dvc push --run-cache
      - name: Metrics against the default branch
        run: |
          {
            echo "## dvc metrics diff (vs ${{ github.event.repository.default_branch }})"
            echo
            .venv/bin/dvc metrics diff --md "origin/${{ github.event.repository.default_branch }}" || true
            echo
            echo "## Scoreboard"
            .venv/bin/dvc metrics show --md
          } >> "$GITHUB_STEP_SUMMARY"
      - name: Regression gate
        run: PATH="$PWD/.venv/bin:$PATH" python -m pipeline.gate
      - uses: actions/upload-artifact@v4
        if: always()
        with:
          name: metrics
          path: |
            metrics/
            dvc.lock
