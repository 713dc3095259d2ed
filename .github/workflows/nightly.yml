# Nightly robustness campaign (example workflow): thousands of Monte Carlo runs of
# campaigns/nightly.toml, the HTML report and results uploaded as an artifact, the JUnit verdict
# (one test case per invariant gate) published on the run, and a comparison page against last
# night's results. The job fails exactly when `ncsverify run` does not pass (1: a gate failed,
# 2: a usage or environment error, 3: inconclusive, 4: errored runs or an internal error), after
# everything has been uploaded.
name: nightly

on:
  schedule:
    - cron: "17 2 * * *"  # 02:17 UTC every night
  workflow_dispatch: {}

permissions:
  contents: read
  actions: read    # download last night's artifact
  checks: write    # publish the JUnit report

concurrency:
  group: nightly
  cancel-in-progress: false

jobs:
  campaign:
    runs-on: ubuntu-latest
    timeout-minutes: 360
    steps:
      - uses: actions/checkout@v4

      - uses: actions/setup-python@v5
        with:
          python-version: "3.11"
          cache: pip

      - name: Install
        run: |
          python -m pip install --upgrade pip
          pip install -e '.[dev]'

      - name: Run the nightly campaign
        id: campaign
        shell: bash
        run: |
          set +e
          python -m ncsverify run campaigns/nightly.toml --jobs 2 --out reports/nightly --junit reports/nightly/junit.xml
          code=$?
          set -e
          echo "exit_code=$code" >> "$GITHUB_OUTPUT"
          echo "ncsverify run exited with $code"

      - name: Download last night's results
        id: previous
        if: always()
        continue-on-error: true
        uses: dawidd6/action-download-artifact@v6
        with:
          workflow: nightly.yml
          name: nightly-report
          path: reports/previous
          branch: ${{ github.ref_name }}
          workflow_conclusion: ""
          if_no_artifact_found: warn

      - name: Compare with last night
        if: always()
        shell: bash
        run: |
          if [ -f reports/previous/manifest.json ] && [ -f reports/nightly/manifest.json ]; then
            python -m ncsverify report --compare reports/previous reports/nightly -o reports/nightly/compare.html
          else
            echo "no previous nightly results to compare with"
          fi

      - name: Upload the report folder
        if: always()
        uses: actions/upload-artifact@v4
        with:
          name: nightly-report
          path: reports/nightly
          retention-days: 30
          if-no-files-found: warn

      - name: Publish the JUnit verdict
        if: always()
        uses: mikepenz/action-junit-report@v4
        with:
          report_paths: reports/nightly/junit.xml
          check_name: nightly invariants
          fail_on_failure: false
          require_tests: true

      - name: Keep the campaign's exit code
        if: always()
        shell: bash
        run: exit "${{ steps.campaign.outputs.exit_code || 2 }}"
