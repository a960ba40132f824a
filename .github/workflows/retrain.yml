# Scheduled retraining: rebuild what changed, gate on unseen-category metrics, share the cache.
# Executed end to end by tests/test_retrain_workflow.py through .ci/run_workflow.py
# (a local stand-in for the runner) against an S3 server on loopback.
name: retrain
on:
  schedule:
    - cron: "17 3 * * 1"   # Mondays 03:17 UTC
  workflow_dispatch: {}

jobs:
  retrain:
    runs-on: ubuntu-latest
    timeout-minutes: 120
    permissions:
      contents: write        # push the retrain/<date> branch and the version tags
      pull-requests: write   # open the pull request
    env:
      # A DVC remote from repository secrets, e.g. s3://bucket/sacpose. Unset: no shared cache.
      DVC_REMOTE_URL: ${{ secrets.DVC_REMOTE_URL }}
      # Only for an S3-compatible server (MinIO, Ceph, ...); empty for AWS itself.
      DVC_REMOTE_ENDPOINT_URL: ${{ secrets.DVC_REMOTE_ENDPOINT_URL }}
      AWS_ACCESS_KEY_ID: ${{ secrets.AWS_ACCESS_KEY_ID }}
      AWS_SECRET_ACCESS_KEY: ${{ secrets.AWS_SECRET_ACCESS_KEY }}
      AWS_DEFAULT_REGION: ${{ secrets.AWS_DEFAULT_REGION }}
      # Credentials come from the secrets: never ask an instance-metadata service for them.
      AWS_EC2_METADATA_DISABLED: "true"
    steps:
      - uses: actions/checkout@v4
        with:
          fetch-depth: 0   # `dvc metrics diff` compares against the default branch
      - uses: actions/setup-python@v5
        with:
          python-version: "3.11"
      # The venv is big (torch, bpy); restore it when the dependency declarations are unchanged.
      - uses: actions/cache@v4
        with:
          path: .venv
          key: venv-${{ runner.os }}-py3.11-s3-${{ hashFiles('pyproject.toml', 'constraints.txt') }}
      # Only the Debian packages need root. The rest runs as the runner user, so the venv is
      # its own and python3.11 is the one setup-python put on its PATH (sudo would drop it).
      - name: System packages (root)
        run: sudo bash .ci/system-deps.sh
      - name: Set up the venv
        run: make setup EXTRAS=s3
      - name: Configure the remote
        if: env.DVC_REMOTE_URL != ''
        run: |
          .venv/bin/dvc remote add -d -f ci "$DVC_REMOTE_URL"
          .venv/bin/dvc remote modify ci region "${AWS_DEFAULT_REGION:-us-east-1}"
          if [ -n "$DVC_REMOTE_ENDPOINT_URL" ]; then
            .venv/bin/dvc remote modify ci endpointurl "$DVC_REMOTE_ENDPOINT_URL"
          fi
      - name: No remote
        if: env.DVC_REMOTE_URL == ''
        run: echo "::notice::DVC_REMOTE_URL is not set; no shared cache, everything is rebuilt"
      # A configured remote that cannot be read fails the job here, in one line, rather than
      # retraining everything without the cache.
      - name: Pull the data and the run cache
        if: env.DVC_REMOTE_URL != ''
        run: |
          if ! log=$(.venv/bin/dvc pull --run-cache --allow-missing 2>&1); then
            echo "::error::DVC remote $DVC_REMOTE_URL is unreachable or refused the credentials: $(grep -m1 ERROR <<<"$log")"
            exit 1
          fi
          tail -n 3 <<<"$log"
      # --pull: a stage whose run is in the run cache is restored, its outputs fetched from the remote.
      - name: Reproduce
        run: PATH="$PWD/.venv/bin:$PATH" dvc repro --pull
      # dvc push skips `cache: false` outputs (metrics, plots), which a run-cache entry needs too
      - name: Push the outputs and the run cache
        if: env.DVC_REMOTE_URL != ''
        run: |
          .venv/bin/dvc push --run-cache
          .venv/bin/python .ci/push_uncached_outputs.py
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
        run: PATH="$PWD/.venv/bin:$PATH" python -m pipeline.stages.gate
      # Only a model that passed the gate and is in the remote ships: a branch with dvc.lock and
      # metrics/, the GTO tags sacpose@vX.Y.Z and sacpose#prod#N, and a pull request (gh, which
      # GitHub's runners have). Nothing changed since main or the last version: nothing is pushed.
      - name: Ship the model
        if: env.DVC_REMOTE_URL != ''
        env:
          GH_TOKEN: ${{ github.token }}
        run: PATH="$PWD/.venv/bin:$PATH" python .ci/ship_model.py --base "${{ github.event.repository.default_branch }}"
      - uses: actions/upload-artifact@v4
        if: always()
        with:
          name: metrics
          path: |
            metrics/
            dvc.lock
