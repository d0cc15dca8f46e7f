"""Collection, storage and reading of teacher-student driving datasets. Never imports distill."""
