defaults:
  - default

root_data_dir: "/data"
