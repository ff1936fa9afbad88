"""The command-line jobs behind `inclet-trainer train | experiment | evaluate-vectors | main | render`, one module each,
and what they share: a run trained in the terminal (`terminal_run`), an embedded encoder (`encoder_process`) and
a run's vectors fetched under a progress bar (`fetch_vectors`)."""
