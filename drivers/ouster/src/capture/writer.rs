//! pcap writer (being written)
