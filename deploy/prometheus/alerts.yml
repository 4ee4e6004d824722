# Alert rules for a bloodscan server scraped by Prometheus (deploy/prometheus/prometheus.yml).
# `promtool check rules` and `promtool test rules tests/prometheus/alerts_test.yml` run them in
# scripts/test.
groups:
  - name: bloodscan
    rules:
      - alert: BloodscanMicroscopeOffline
        # Active but silent for 10 minutes: agents long-poll every 30 s, so this is a dead Pi,
        # a dead network or a stopped agent.
        expr: bloodscan_microscopes{status="offline"} > 0
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "{{ $value }} enrolled microscope(s) have not been heard from for 10 minutes"
          description: "See the fleet page; `journalctl -u bloodscan-agent` on the microscope says why."

      - alert: BloodscanScansFailing
        # Any scan that ended failed in the last hour (every retry used up); failed jobs only
        # ever grow in number, so the hour's range is how many.
        expr: max_over_time(bloodscan_jobs{state="failed"}[1h]) - min_over_time(bloodscan_jobs{state="failed"}[1h]) > 0
        labels:
          severity: warning
        annotations:
          summary: "{{ $value }} scan(s) failed in the last hour"
          description: "The job's events on the review page say which attempt ended how."

      - alert: BloodscanFocusQualityFalling
        # More than 10 % of the stacks stored in the last hour were not accepted outright
        # (unverified, fail-safe tripped, or failed), over at least 20 stacks.
        expr: |
          (
            sum(increase(bloodscan_stacks_stored_total{outcome=~"unverified|failsafe_tripped|failed"}[1h]))
              / sum(increase(bloodscan_stacks_stored_total{outcome!="no_sample"}[1h]))
          ) > 0.10
          and sum(increase(bloodscan_stacks_stored_total{outcome!="no_sample"}[1h])) >= 20
        for: 15m
        labels:
          severity: warning
        annotations:
          summary: "{{ $value | humanizePercentage }} of the last hour's stacks were not accepted"
          description: "The fleet page's focus quality per microscope shows which one; check its oil, slide and stage."

      - alert: BloodscanQueueStale
        # A queued scan has waited an hour: no microscope that can take it is free, or none is
        # enrolled (the queue page says which).
        expr: bloodscan_oldest_queued_job_age_seconds > 3600
        labels:
          severity: warning
        annotations:
          summary: "A scan has been queued for {{ $value | humanizeDuration }}"
          description: "The queue page marks a job no enrolled microscope can take as unschedulable."

      - alert: BloodscanDiskLow
        # Under a tenth of the data directory's filesystem free: uploads stage there (and SQLite
        # writes there); once it is full they are refused with 507 and agents keep their spools.
        expr: bloodscan_disk_free_bytes / bloodscan_disk_size_bytes < 0.10
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "{{ $value | humanizePercentage }} of the server's data disk is free"
          description: "Free space (old recordings and slides under the data directory can go), or grow the disk, before uploads are refused."

      - alert: BloodscanReviewersDisagree
        # Over the last two days, reviewers disagreed with the smart stack on more than a fifth
        # of one clinic's fields they judged for focus (accepted fields marked out of focus,
        # flagged fields marked in focus), over at least 5 such marks: its microscopes'
        # focus-quality figures can no longer be trusted to judge themselves. By clinic, whose
        # label stays bounded (`metrics_clinics`); the fleet page names the microscope.
        expr: |
          (
            sum by (clinic) (delta(bloodscan_review_marks{verdict=~"missed|false_alarm"}[2d]))
              / sum by (clinic) (delta(bloodscan_review_marks{verdict=~"agreed|missed|false_alarm"}[2d]))
          ) > 0.20
          and sum by (clinic) (delta(bloodscan_review_marks{verdict=~"agreed|missed|false_alarm"}[2d])) >= 5
        labels:
          severity: warning
        annotations:
          summary: "Reviewers in clinic {{ $labels.clinic }} disagreed with the focus verdicts on {{ $value | humanizePercentage }} of the fields they judged"
          description: "The fleet page's Reviewers disagree column (filtered to the clinic) names the microscope; check its z step, stain and illumination."
