# Alert rules for a decent-vla federation (loaded by prometheus.yml; each alert has
# firing and quiet cases in alerts_test.yml: promtool test rules alerts_test.yml).
#
# Durations are starting points: set DvlaNoRoundProgress's 30m above your slowest round
# (histogram dvla_server_round_duration_seconds) and its for/30m to match.
groups:
  - name: dvla
    rules:
      - alert: DvlaNoRoundProgress
        # No round checkpointed for 30 minutes by a server that has run at least that long
        # (a server just (re)started is resuming, and the first round includes the sites'
        # start-up). A finished experiment's server exits, so its series go stale instead.
        expr: |
          increase(dvla_server_rounds_completed_total[30m]) == 0
          and on (job, instance) (time() - process_start_time_seconds) > 30 * 60
        for: 5m
        labels:
          severity: warning
        annotations:
          summary: "dvla-server {{ $labels.instance }}: no round completed in 30 minutes"
          description: >-
            The open round (dvla_server_round) has not closed: sites below quorum, a
            site stuck, or a slow aggregation. Check dvla_server_active_sites and the
            server log (round.quorum_missed, round.sites_lost).

      - alert: DvlaSelectedSiteGone
        # Fewer live sites than the open round selected: a selected site stopped
        # heartbeating (the round then waits for its lease to run out, or its deadline).
        # Live sites that were not selected can mask one gone, so this is a lower bound.
        expr: dvla_server_active_sites < dvla_server_selected_sites
        for: 2m
        labels:
          severity: warning
        annotations:
          summary: "dvla-server {{ $labels.instance }}: a site selected for the round is gone"
          description: >-
            {{ $value }} sites live while the open round selected more. Look for the
            site whose dvla-client target is down or whose log stopped.

      - alert: DvlaUpdatesRejected
        # A late upload after a round closed is normal now and then; a steady stream of
        # refusals is a site with the wrong weights, scope, version or certificate, or a
        # hostile one. `reason` is the stable refusal reason.
        expr: sum by (job, instance, reason) (increase(dvla_server_updates_rejected_total[15m])) > 5
        for: 5m
        labels:
          severity: warning
        annotations:
          summary: "dvla-server {{ $labels.instance }}: updates rejected ({{ $labels.reason }})"
          description: >-
            {{ $value | printf "%.0f" }} requests or uploads refused with reason
            {{ $labels.reason }} in 15 minutes (request.rejected in the server log).

      - alert: DvlaCheckpointFailing
        # The coordinator retries a checkpoint write 3 times before the server exits with
        # code 6; any failure means the state directory's disk needs attention now.
        expr: increase(dvla_server_checkpoint_failures_total[15m]) > 0
        labels:
          severity: critical
        annotations:
          summary: "dvla-server {{ $labels.instance }}: a checkpoint write failed"
          description: >-
            Checkpoint writes failed in the last 15 minutes (checkpoint.failed in the log):
            disk full or an I/O error under --state-dir. The previous checkpoint is intact.

      - alert: DvlaTlsCertificateExpiring
        # make-certs.sh certificates last 825 days by default; renew with it before this.
        expr: |
          {__name__=~"dvla_(server|client)_tls_certificate_expiry_timestamp_seconds"}
            - time() < 14 * 86400
        labels:
          severity: warning
        annotations:
          summary: "{{ $labels.job }} {{ $labels.instance }}: TLS certificate expires soon"
          description: >-
            The certificate expires in {{ $value | humanizeDuration }}; a site whose
            certificate expired cannot connect. Renew it (deploy/make-certs.sh) and restart.

      - alert: DvlaTargetDown
        # A daemon that exits ends its series, so the other alerts go quiet: this one
        # notices. A server also exits when its experiment completes; silence it then.
        expr: up{job=~"dvla-server|dvla-client"} == 0
        for: 5m
        labels:
          severity: warning
        annotations:
          summary: "{{ $labels.job }} {{ $labels.instance }} is not answering scrapes"
          description: "Prometheus has not scraped {{ $labels.instance }} for 5 minutes."
