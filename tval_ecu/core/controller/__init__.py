"""The TVAL controller: DCEE action, reactive front wheel, regulation and blending."""
