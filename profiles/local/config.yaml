# Snakemake 9 profile: run on this machine.
#   snakemake --profile profiles/local [--configfile my_study.yaml]
cores: 2
keep-going: true
rerun-incomplete: true
printshellcmds: true
