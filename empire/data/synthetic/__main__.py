"""`python -m empire.data.synthetic --out DIR ...` (empire.data.synthetic.recording.main)."""

from empire.data.synthetic.recording import main

main()
