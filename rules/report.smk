# report: one self-contained page per capture over every stage's folder (hifihead report),
# results/CAPTURE/report/index.html. Its inputs are the stage folders the DAG makes (and the
# score when the capture has ground truth), so it is rebuilt when any of them changes.


rule report:
    input:
        report_inputs,
    output:
        report=directory(f"{RESULTS}/{{capture}}/report"),
    params:
        capture_dir=lambda wc: f"{RESULTS}/{wc.capture}",
        hifihead=HIFIHEAD,
    log:
        f"logs/{{capture}}/report.log",
    threads: 1
    resources:
        mem_mb=2000,
        runtime=10,
    conda:
        "../envs/hifihead.yaml"
    shell:
        "{params.hifihead} report {params.capture_dir:q} --out {output.report:q} > {log:q} 2>&1"
