# Found by Snakemake itself beside workflow/Snakefile (its workflow profile), so a plain `snakemake` run keeps
# the pipeline's two rules (ulee_core.pipeline.SNAKEMAKE_ALWAYS passes them too):
# a job killed mid-run (outputs marked incomplete) runs again;
rerun-incomplete: true
# only a missing output, or a newer input (the figures' inputs alone are not `ancient`), makes a job run: never a
# changed rule, parameter or code, which would rerun hours of finished training after an edit of the Snakefile
rerun-triggers: mtime
