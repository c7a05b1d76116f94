# tools/fake_devices
