# ldvtool calibration file: units mm, s, mm/s, rad/s; frame: calibration camera
format: ldvtool-calibration
version: 1
units:
  length: mm
origin: [8.3, 3.9, 1540.4]
beams:
- id: 1
  origin: [120.0, 60.0, 0.0]
  direction: [-0.0420855342322, -0.013320336175, 0.999025213122]
  scan: [-1.2061, -0.3819]
- id: 2
  origin: [120.0, 60.0, 0.0]
  direction: [-0.117052700519, -0.0132404991815, 0.993037438611]
  scan: [-3.3613, -0.3819]
- id: 3
  origin: [-476.369640787, 27.2392856944, 0.0]
  direction: [0.262357113096, 0.00737812573762, 0.96494264517]
  scan: [7.6052, 0.219]
- id: 4
  origin: [-468.183333596, 13.0601857126, 0.0]
  direction: [0.297007766151, -0.0583094347844, 0.953093068205]
  scan: [8.6542, -1.7505]
- id: 5
  origin: [48.6577375226, -502.704287279, 0.0]
  direction: [-0.0311879959029, 0.27113717261, 0.962035312523]
  scan: [-0.9284, 7.8699]
- id: 6
  origin: [56.6234640225, -488.907244262, 0.0]
  direction: [0.00794000808724, 0.33249889102, 0.943070222063]
  scan: [0.2412, 9.7106]
camera:
  image_size: [640, 512]
  matrix: [[704.0, 0.0, 322.56], [0.0, 704.352, 254.464], [0.0, 0.0, 1.0]]
  distortion: [-0.12, 0.09, 0.0006, -0.0004, -0.02]
  source: ldvtool simulate calibration (truth)
provenance:
  tool: ldvtool
  version: 0.1.0
  written_utc: '2026-12-13T21:11:53Z'
  command: ldvtool simulate calibration -o /tmp/exds --size 640x512 --poses 3 --intrinsic-views 0 --camera-file
    --seed 2017
