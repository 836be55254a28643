# promtool unit tests of alerts.yml: every alert firing, and quiet where it should be.
#   promtool test rules deploy/prometheus/alerts_test.yml
# Series times start at 0 (time() is the evaluation time in seconds).
rule_files:
  - alerts.yml
evaluation_interval: 1m

tests:
  # -- DvlaNoRoundProgress --------------------------------------------------------------
  - name: no round for 30 minutes fires
    interval: 1m
    input_series:
      - series: 'dvla_server_rounds_completed_total{job="dvla-server",instance="srv:9100"}'
        values: "3x60"
      - series: 'process_start_time_seconds{job="dvla-server",instance="srv:9100"}'
        values: "0x60"
    alert_rule_test:
      - eval_time: 30m
        alertname: DvlaNoRoundProgress
        exp_alerts: []  # the process has not run 30 minutes yet
      - eval_time: 40m
        alertname: DvlaNoRoundProgress
        exp_alerts:
          - exp_labels: {severity: warning, job: dvla-server, instance: "srv:9100"}
            exp_annotations:
              summary: "dvla-server srv:9100: no round completed in 30 minutes"
              description: >-
                The open round (dvla_server_round) has not closed: sites below quorum, a
                site stuck, or a slow aggregation. Check dvla_server_active_sites and the
                server log (round.quorum_missed, round.sites_lost).

  - name: rounds completing, or a server just restarted, stay quiet
    interval: 1m
    input_series:
      # A round every 10 minutes.
      - series: 'dvla_server_rounds_completed_total{job="dvla-server",instance="a:9100"}'
        values: "0x9 1x9 2x9 3x9 4x9 5x9"
      - series: 'process_start_time_seconds{job="dvla-server",instance="a:9100"}'
        values: "0x60"
      # No round, but restarted at 30m (its counter reset to 0): it is resuming.
      - series: 'dvla_server_rounds_completed_total{job="dvla-server",instance="b:9100"}'
        values: "2x29 0x30"
      - series: 'process_start_time_seconds{job="dvla-server",instance="b:9100"}'
        values: "0x29 1800x30"
    alert_rule_test:
      - eval_time: 45m
        alertname: DvlaNoRoundProgress
        exp_alerts: []

  # -- DvlaSelectedSiteGone -------------------------------------------------------------
  - name: a selected site gone
    interval: 1m
    input_series:
      - series: 'dvla_server_selected_sites{job="dvla-server",instance="srv:9100"}'
        values: "2x10"
      - series: 'dvla_server_active_sites{job="dvla-server",instance="srv:9100"}'
        values: "2 2 1x8"
    alert_rule_test:
      - eval_time: 3m
        alertname: DvlaSelectedSiteGone
        exp_alerts: []  # pending: a heartbeat may just be late
      - eval_time: 6m
        alertname: DvlaSelectedSiteGone
        exp_alerts:
          - exp_labels: {severity: warning, job: dvla-server, instance: "srv:9100"}
            exp_annotations:
              summary: "dvla-server srv:9100: a site selected for the round is gone"
              description: >-
                1 sites live while the open round selected more. Look for the
                site whose dvla-client target is down or whose log stopped.

  - name: all selected sites live, or no round open, stays quiet
    interval: 1m
    input_series:
      - series: 'dvla_server_selected_sites{job="dvla-server",instance="a:9100"}'
        values: "2x10"
      - series: 'dvla_server_active_sites{job="dvla-server",instance="a:9100"}'
        values: "3x10"
      # Between rounds (and after the last one) nothing is selected.
      - series: 'dvla_server_selected_sites{job="dvla-server",instance="b:9100"}'
        values: "0x10"
      - series: 'dvla_server_active_sites{job="dvla-server",instance="b:9100"}'
        values: "1x10"
    alert_rule_test:
      - eval_time: 9m
        alertname: DvlaSelectedSiteGone
        exp_alerts: []

  # -- DvlaUpdatesRejected --------------------------------------------------------------
  - name: a steady stream of rejections fires, by reason
    interval: 1m
    input_series:
      - series: 'dvla_server_updates_rejected_total{job="dvla-server",instance="srv:9100",reason="bad_digest"}'
        values: "0+1x40"
      - series: 'dvla_server_updates_rejected_total{job="dvla-server",instance="srv:9100",reason="round_closed"}'
        values: "0 1 1 2x37"  # two late uploads: normal
    alert_rule_test:
      - eval_time: 30m
        alertname: DvlaUpdatesRejected
        exp_alerts:
          - exp_labels:
              severity: warning
              job: dvla-server
              instance: "srv:9100"
              reason: bad_digest
            exp_annotations:
              summary: "dvla-server srv:9100: updates rejected (bad_digest)"
              description: >-
                15 requests or uploads refused with reason
                bad_digest in 15 minutes (request.rejected in the server log).

  - name: no rejections stays quiet
    interval: 1m
    input_series:
      - series: 'dvla_server_updates_rejected_total{job="dvla-server",instance="srv:9100",reason="bad_digest"}'
        values: "0x40"
    alert_rule_test:
      - eval_time: 30m
        alertname: DvlaUpdatesRejected
        exp_alerts: []

  # -- DvlaCheckpointFailing ------------------------------------------------------------
  - name: a failed checkpoint write fires at once
    interval: 1m
    input_series:
      - series: 'dvla_server_checkpoint_failures_total{job="dvla-server",instance="srv:9100"}'
        values: "0 0 0 1 1 1 1"
    alert_rule_test:
      - eval_time: 2m
        alertname: DvlaCheckpointFailing
        exp_alerts: []
      - eval_time: 4m
        alertname: DvlaCheckpointFailing
        exp_alerts:
          - exp_labels: {severity: critical, job: dvla-server, instance: "srv:9100"}
            exp_annotations:
              summary: "dvla-server srv:9100: a checkpoint write failed"
              description: >-
                Checkpoint writes failed in the last 15 minutes (checkpoint.failed in the log):
                disk full or an I/O error under --state-dir. The previous checkpoint is intact.

  - name: no checkpoint failures stays quiet
    interval: 1m
    input_series:
      - series: 'dvla_server_checkpoint_failures_total{job="dvla-server",instance="srv:9100"}'
        values: "0x20"
    alert_rule_test:
      - eval_time: 15m
        alertname: DvlaCheckpointFailing
        exp_alerts: []

  # -- DvlaTlsCertificateExpiring -------------------------------------------------------
  - name: a certificate within 14 days fires, one further out does not
    interval: 1m
    input_series:
      # notAfter 1,000,060 s after 0: 11.6 days ahead at the evaluation at 1m.
      - series: 'dvla_server_tls_certificate_expiry_timestamp_seconds{job="dvla-server",instance="srv:9100"}'
        values: "1000060x5"
      # 30 days ahead: quiet.
      - series: 'dvla_client_tls_certificate_expiry_timestamp_seconds{job="dvla-client",instance="s0:9101",site="site-0"}'
        values: "2592000x5"
    alert_rule_test:
      - eval_time: 1m
        alertname: DvlaTlsCertificateExpiring
        exp_alerts:
          - exp_labels:
              severity: warning
              job: dvla-server
              instance: "srv:9100"
            exp_annotations:
              summary: "dvla-server srv:9100: TLS certificate expires soon"
              description: >-
                The certificate expires in 11d 13h 46m 40s; a site whose
                certificate expired cannot connect. Renew it (deploy/make-certs.sh) and restart.

  - name: a plaintext federation has no expiry series and stays quiet
    interval: 1m
    input_series:
      - series: 'dvla_server_round{job="dvla-server",instance="srv:9100"}'
        values: "1x5"
    alert_rule_test:
      - eval_time: 2m
        alertname: DvlaTlsCertificateExpiring
        exp_alerts: []

  # -- DvlaTargetDown -------------------------------------------------------------------
  - name: a site not answering scrapes for 5 minutes fires; the live server does not
    interval: 1m
    input_series:
      - series: 'up{job="dvla-client",instance="s0:9101",site="site-0"}'
        values: "1 1 0x10"
      - series: 'up{job="dvla-server",instance="srv:9100"}'
        values: "1x12"
    alert_rule_test:
      - eval_time: 4m
        alertname: DvlaTargetDown
        exp_alerts: []
      - eval_time: 8m
        alertname: DvlaTargetDown
        exp_alerts:
          - exp_labels:
              severity: warning
              job: dvla-client
              instance: "s0:9101"
              site: site-0
            exp_annotations:
              summary: "dvla-client s0:9101 is not answering scrapes"
              description: "Prometheus has not scraped s0:9101 for 5 minutes."
