"""What the server keeps on disk, apart from the logic that uses it.

- ``files``: writing a file whole or not at all (atomic replace, fsync of the file and its folder);
- ``records``: the JSON records of sessions (``session.json``) and jobs (``job.json``) and their folders;
- ``frame_records``: the sealed per-frame lines of a session journal's ``frames.jsonl``;
- ``journal``: a push session's journal (a scanfuse recording that grows frame by frame) and its restore.
"""
