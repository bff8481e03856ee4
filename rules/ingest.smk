# ingest: any supported RGB-D capture -> canonical capture folder.


rule ingest:
    input:
        capture_sources,
    output:
        capture=directory(f"{RESULTS}/{{capture}}/capture"),
    params:
        fmt=lambda wc: capture_config(wc.capture).get("format", "auto"),
        rotate=lambda wc: capture_config(wc.capture).get("rotate", "auto"),
        hifihead=HIFIHEAD,
    log:
        f"logs/{{capture}}/ingest.log",
    threads: 1
    resources:
        mem_mb=2000,
        runtime=10,
    conda:
        "../envs/hifihead.yaml"
    shell:
        "{params.hifihead} ingest {input:q} --out {output.capture:q} --format {params.fmt} "
        "--rotate {params.rotate} > {log:q} 2>&1"
