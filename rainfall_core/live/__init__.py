"""Live facility mode: the sensor's own stream in, a live estimate out.

- ``velodyne``: VLS-128 / VLP-32C data and position packets (encoder for the simulator, the
  ``velodyne-decoder`` wrapper with packet checks);
- ``pcap``: pcap recordings (writer, reader; a ``.pcap`` reads like a bag);
- ``sources``: ``velodyne://``, ``pcap:``, ``bag:`` behind one interface, with counters;
- ``simsensor``: the simulator as a sensor (UDP stream, pcap sessions);
- ``stream``: the streaming core (crop, online noise, features, windows, posterior);
- ``runner``: the live loop (threads, ring buffer, status);
- ``disdrometer``: Parsivel2 telegrams over serial/TCP, followed logs and CSVs;
- ``record``: a live run written as a session directory.
"""
