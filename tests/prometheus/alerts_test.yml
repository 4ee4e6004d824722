# promtool's unit tests of deploy/prometheus/alerts.yml (`promtool test rules`): each alert fires
# on the series that should raise it, and stays quiet on those that should not.
rule_files:
  - ../../deploy/prometheus/alerts.yml

evaluation_interval: 1m

tests:
  - interval: 1m
    input_series:
      # One microscope silent from minute 5 on; one online throughout.
      - series: 'bloodscan_microscopes{status="offline"}'
        values: '0x4 1x20'
      - series: 'bloodscan_microscopes{status="online"}'
        values: '1x25'
    alert_rule_test:
      - eval_time: 10m
        alertname: BloodscanMicroscopeOffline
        exp_alerts: []
      - eval_time: 16m
        alertname: BloodscanMicroscopeOffline
        exp_alerts:
          - exp_labels: {severity: warning, status: offline}
            exp_annotations:
              summary: "1 enrolled microscope(s) have not been heard from for 10 minutes"
              description: "See the fleet page; `journalctl -u bloodscan-agent` on the microscope says why."

  - interval: 1m
    input_series:
      # Two failed jobs by minute 30.
      - series: 'bloodscan_jobs{state="failed"}'
        values: '0x20 1x5 2x40'
    alert_rule_test:
      - eval_time: 15m
        alertname: BloodscanScansFailing
        exp_alerts: []
      - eval_time: 40m
        alertname: BloodscanScansFailing
        exp_alerts:
          - exp_labels: {severity: warning, state: failed}
            exp_annotations:
              summary: "2 scan(s) failed in the last hour"
              description: "The job's events on the review page say which attempt ended how."

  - interval: 1m
    input_series:
      # 2 stacks a minute; from minute 30 one of them a minute is unverified (50 %).
      - series: 'bloodscan_stacks_stored_total{outcome="accepted"}'
        values: '0+2x30 60+1x60'
      - series: 'bloodscan_stacks_stored_total{outcome="unverified"}'
        values: '0x30 0+1x60'
      - series: 'bloodscan_stacks_stored_total{outcome="no_sample"}'
        values: '0+5x90'
    alert_rule_test:
      - eval_time: 25m
        alertname: BloodscanFocusQualityFalling
        exp_alerts: []
      - eval_time: 80m
        alertname: BloodscanFocusQualityFalling
        exp_alerts:
          - exp_labels: {severity: warning}
            exp_annotations:
              summary: "41.53% of the last hour's stacks were not accepted"
              description: "The fleet page's focus quality per microscope shows which one; check its oil, slide and stage."

  - interval: 1m
    input_series:
      - series: 'bloodscan_oldest_queued_job_age_seconds'
        values: '0+60x90'
    alert_rule_test:
      - eval_time: 30m
        alertname: BloodscanQueueStale
        exp_alerts: []
      - eval_time: 75m
        alertname: BloodscanQueueStale
        exp_alerts:
          - exp_labels: {severity: warning}
            exp_annotations:
              summary: "A scan has been queued for 1h 15m 0s"
              description: "The queue page marks a job no enrolled microscope can take as unschedulable."

  - interval: 1m
    input_series:
      # A 100 GB disk filling from 50 GB free to 5 GB free over the first 45 minutes.
      - series: 'bloodscan_disk_size_bytes'
        values: '100000000000x60'
      - series: 'bloodscan_disk_free_bytes'
        values: '50000000000-1000000000x45 5000000000x15'
    alert_rule_test:
      - eval_time: 30m
        alertname: BloodscanDiskLow
        exp_alerts: []
      - eval_time: 55m
        alertname: BloodscanDiskLow
        exp_alerts:
          - exp_labels: {severity: warning}
            exp_annotations:
              summary: "5% of the server's data disk is free"
              description: "Free space (old recordings and slides under the data directory can go), or grow the disk, before uploads are refused."

  - interval: 1h
    input_series:
      # Clinic kisumu: reviewers agree on 1 field an hour; from hour 48 on, one field an hour is
      # accepted but marked out of focus as well (a half disagreeing). lodwar agrees throughout.
      - series: 'bloodscan_review_marks{clinic="kisumu",verdict="agreed"}'
        values: '0+1x96'
      - series: 'bloodscan_review_marks{clinic="kisumu",verdict="missed"}'
        values: '0x48 0+1x48'
      - series: 'bloodscan_review_marks{clinic="kisumu",verdict="false_alarm"}'
        values: '0x96'
      - series: 'bloodscan_review_marks{clinic="lodwar",verdict="agreed"}'
        values: '0+2x96'
      - series: 'bloodscan_review_marks{clinic="lodwar",verdict="missed"}'
        values: '0x96'
    alert_rule_test:
      - eval_time: 47h
        alertname: BloodscanReviewersDisagree
        exp_alerts: []
      - eval_time: 96h
        alertname: BloodscanReviewersDisagree
        exp_alerts:
          - exp_labels: {severity: warning, clinic: kisumu}
            exp_annotations:
              summary: "Reviewers in clinic kisumu disagreed with the focus verdicts on 49.47% of the fields they judged"
              description: "The fleet page's Reviewers disagree column (filtered to the clinic) names the microscope; check its z step, stain and illumination."
